"""CPU multi-view stereo for a COLMAP dense workspace (see stage.run_dense)."""
