HELP = "Find and remove the extrapolated cocoon around a reconstructed mesh"
NOT_BUILT = "tracked in issue #5"
