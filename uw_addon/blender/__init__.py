"""Everything that builds or reads Blender data: the only package of the core that imports ``bpy``.

``session`` opens and saves .blend files, ``mesh`` moves bulk data with
``foreach_get``/``foreach_set``, ``import_scene`` builds an import plan, ``trim`` previews
and deletes the cocoon, ``textures`` gathers an object's texture pages for recolouring,
``scene`` builds the pipeline's scene and exports it. ``bpy`` is imported inside the
functions, so importing this package does not need Blender.
"""
