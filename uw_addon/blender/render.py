"""Stills of the model for the pipeline's report, with Blender's own Workbench renderer.

One viewpoint for all of them, between two neighbouring photos (centres lerped, rotations
slerped: :func:`uw_addon.geometry.camera.between`), so the stills before trimming, after it
and after recolouring compare pixel for pixel. Workbench, because it renders headless in
about a second (docs/decisions/report-stills-workbench.md). Colours
go out through the "Standard" view transform (AgX, the default, would change them: the
recolouring's effect is the point of the last still). Back faces are culled: from a camera
inside the Poisson cocoon its faces are seen from behind, and the stills show what is inside.

Every setting changed on the scene is put back, and the viewpoint's camera and the untrimmed
mesh are removed: the saved ``model.blend`` is as it would be without the stills.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

from ..geometry.camera import between, neighbouring_pair
from ..import_model.plan import blender_intrinsics, camera_matrix_world
from ..io.files import atomic_path
from ..io.ply import read_ply
from .import_scene import _set_intrinsics
from .mesh import mesh_from_arrays
from .session import native_stderr_logged

WIDTH = 640  # pixels: a still costs about a second


class ReportRenders:
    """The stills of one scene, from one viewpoint between two of ``cameras`` (geometry Cameras)."""

    def __init__(self, scene, cameras, extent: float, folder: Path):
        import bpy  # lazy: the core imports without Blender
        from mathutils import Matrix  # lazy: the core imports without Blender

        self.scene, self.folder = scene, Path(folder)
        first, second = neighbouring_pair(cameras)
        self.view = between(first, second)
        intrinsics = blender_intrinsics(self.view.fx, self.view.fy, self.view.cx, self.view.cy,
                                        self.view.width, self.view.height)
        self.intrinsics = intrinsics
        data = bpy.data.cameras.new("uw report view")
        _set_intrinsics(data, intrinsics, extent)
        self.camera = bpy.data.objects.new("uw report view", data)
        self.camera.matrix_world = Matrix(camera_matrix_world(self.view.R, self.view.t).tolist())
        scene.collection.objects.link(self.camera)
        self.made, self.errors = {}, []

    def close(self) -> None:
        import bpy  # lazy: the core imports without Blender
        data = self.camera.data
        bpy.data.objects.remove(self.camera)
        bpy.data.cameras.remove(data)

    def render(self, name: str, objects, colour: str, light: str = "FLAT") -> Path | None:
        """``objects`` alone, coloured by ``colour`` ("TEXTURE", "VERTEX"...), as ``folder/name``;
        None (and the error kept) when Blender could not render it."""
        import bpy  # lazy: the core imports without Blender
        destination = self.folder / name
        try:
            with self._settings(objects, colour, light), atomic_path(destination) as tmp, native_stderr_logged():
                self.scene.render.filepath = str(tmp)
                bpy.ops.render.render(write_still=True, scene=self.scene.name)
        except Exception as error:  # the stage's model stands without its still
            self.errors.append(f"{name}: not rendered: {error}")
            return None
        self.made[name] = str(destination)
        return destination

    def render_mesh_file(self, name: str, ply_path: Path) -> Path | None:
        """A mesh file (the untrimmed Poisson mesh) with its vertex colours, added for the still only."""
        import bpy  # lazy: the core imports without Blender
        try:
            ply = read_ply(ply_path)
            mesh = mesh_from_arrays("uw report untrimmed", ply.vertices, ply.faces[:, :3],
                                    point_colors=ply.colors[:, :3] if ply.colors is not None else None)
        except Exception as error:
            self.errors.append(f"{name}: not rendered: {ply_path}: {error}")
            return None
        obj = bpy.data.objects.new(mesh.name, mesh)
        self.scene.collection.objects.link(obj)
        colours = mesh.color_attributes
        if colours.active_color is not None:
            colours.render_color_index = colours.active_color_index
        try:
            return self.render(name, [obj], "VERTEX" if ply.colors is not None else "MATERIAL", "STUDIO")
        finally:
            bpy.data.objects.remove(obj)
            bpy.data.meshes.remove(mesh)

    @contextlib.contextmanager
    def _settings(self, objects, colour, light):
        """The scene set for one still, put back afterwards."""
        scene, render, shading = self.scene, self.scene.render, self.scene.display.shading
        saved = [(render, "engine"), (render, "resolution_x"), (render, "resolution_y"),
                 (render, "resolution_percentage"), (render, "pixel_aspect_x"), (render, "pixel_aspect_y"),
                 (render, "filepath"), (render.image_settings, "file_format"),
                 (render.image_settings, "color_mode"), (render, "film_transparent"), (scene, "camera"),
                 (scene.view_settings, "view_transform"), (scene.view_settings, "look"),
                 (shading, "color_type"), (shading, "light"), (shading, "show_backface_culling")]
        values = [(owner, name, getattr(owner, name)) for owner, name in saved]
        hidden = {obj: obj.hide_render for obj in scene.objects}
        try:
            render.engine = "BLENDER_WORKBENCH"
            render.resolution_x = WIDTH
            render.resolution_y = max(int(round(WIDTH * self.view.height / self.view.width)), 1)
            render.resolution_percentage = 100
            render.pixel_aspect_x, render.pixel_aspect_y = (self.intrinsics.pixel_aspect_x,
                                                            self.intrinsics.pixel_aspect_y)
            render.image_settings.file_format = "PNG"
            # Opaque: where there is no model the still is the (dark) background, not a hole
            # that takes the colour of the page behind it.
            render.image_settings.color_mode, render.film_transparent = "RGB", False
            scene.camera = self.camera
            scene.view_settings.view_transform = "Standard"
            scene.view_settings.look = "None"
            shading.color_type, shading.light, shading.show_backface_culling = colour, light, True
            shown = set(objects)
            for obj in hidden:
                obj.hide_render = obj not in shown
            yield
        finally:
            for obj, value in hidden.items():
                obj.hide_render = value
            for owner, name, value in reversed(values):
                setattr(owner, name, value)
