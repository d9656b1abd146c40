HELP = "Run the whole chain: enhance, reconstruct, import, trim, recolour; save .blend and .glb"
NOT_BUILT = "tracked in issue the pipeline issue"
