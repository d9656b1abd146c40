"""The whole pipeline: its run, resume, config, report and web model."""
