HELP = "Enhance photos before reconstruction (Adams local enhancement, or the noise-aware method)"
NOT_BUILT = "tracked in issue #3"
