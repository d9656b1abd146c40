HELP = "Count SIFT keypoints and RANSAC-verified matches, original against enhanced"
NOT_BUILT = "tracked in issue #3"
