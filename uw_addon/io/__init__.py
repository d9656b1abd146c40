"""File formats, with no Blender and no stage logic (in the spirit of the glTF add-on's ``io/``).

``colmap`` (sparse models, binary and text), ``ply``, ``images`` (decode and encode with
clear errors), ``exif``, ``files`` (atomic writes, copies). Everything here reads or
writes bytes; nothing here decides what a stage does with them.
"""
