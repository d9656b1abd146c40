"""The Blender layer: the extension, its operators, panels, jobs and command."""
