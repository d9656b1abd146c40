"""Whole pipeline from the panel: photos to a textured, trimmed, recoloured model.

The native part of the chain (enhance, COLMAP, meshing, texturing: code that can
crash) runs as ``python -m uw_addon pipeline --no-blender`` in a child process
(Blender's Python, which has no ``bpy``); the scene, the recolouring and the files
the CLI writes after it (``model.blend``, ``model.glb``, ``summary.json``) then
come from here, on the main thread (``add_model``: the CLI's ``build_scene``),
without saving the user's open file.
"""

from pathlib import Path

import bpy

from ..uw_addon.blender.scene import add_model
from ..uw_addon.pipeline import PipelineOptions, write_summary
from ..uw_addon.progress import Progress
from ..uw_addon.recolour.options import RecolourOptions
from ..uw_addon.report import PICTURES, write_report
from .arguments import fill_from_settings, with_arguments
from .jobs import JobOperator, child_process_work, report_error
from .reconstruct import DENSE_QUALITIES

LABEL = "Whole Pipeline"
ICON = "PLAY"
OUTPUT_SETTING = "out_dir"  # the panel's "open output folder" button


class UW_PG_pipeline(bpy.types.PropertyGroup):
    images_dir: bpy.props.StringProperty(name="Photos", subtype="DIR_PATH",
                                         description="Folder of survey photos")
    out_dir: bpy.props.StringProperty(name="Output", subtype="DIR_PATH",
                                      description="Folder for enhanced photos, the workspace, model.blend and model.glb")
    enhance: bpy.props.BoolProperty(name="Enhance", default=True, description="Adams local enhancement first")
    dense: bpy.props.BoolProperty(
        name="Dense Surface", default=True,
        description="Depth maps per photo, fused: the mesh gets the scene's real shape (off: the sparse points)")
    dense_quality: bpy.props.EnumProperty(name="Dense Quality", default="medium", items=DENSE_QUALITIES,
                                          description="Image scale and effort of the depth maps")
    trim: bpy.props.BoolProperty(name="Trim Cocoon", default=True,
                                 description="Delete the mesh's extrapolated faces far from the points")
    recolour: bpy.props.BoolProperty(name="Recolour Textures", default=True,
                                     description="Remove the global colour cast of the textures (grey world)")
    mesh_depth: bpy.props.IntProperty(name="Mesh Depth", default=9, min=5, max=13,
                                      description="Poisson octree depth, 5-13 (detail of the mesh; "
                                                  "each step about 4x the faces)")
    page_size: bpy.props.EnumProperty(
        name="Texture Size", default="4096", description="Side of each texture page, in pixels",
        items=[("2048", "2K", "2048 x 2048 pixels"), ("4096", "4K", "4096 x 4096 pixels"),
               ("8192", "8K", "8192 x 8192 pixels")])


Settings = UW_PG_pipeline


class UW_OT_run_pipeline(JobOperator, bpy.types.Operator):
    """Enhance, reconstruct, mesh, trim, texture and recolour, then append the model"""

    bl_idname = "uw.run_pipeline"
    bl_label = "Run Whole Pipeline"
    bl_options = {"REGISTER", "UNDO"}
    no_redo_reason = "the chain runs for minutes and writes its output folder"

    def execute(self, context):
        settings = fill_from_settings(self, context.scene.uw.pipeline)
        images = bpy.path.abspath(settings.images_dir)
        if not images or not Path(images).is_dir():
            self.report({"ERROR"}, f"Photos: '{settings.images_dir}' is not a folder")
            return {"CANCELLED"}
        out = bpy.path.abspath(settings.out_dir) or str(Path(images).resolve().parent / "uw_out")
        argv = ["pipeline", images, "--out", out, "--mesh-depth", str(settings.mesh_depth),
                "--page-size", settings.page_size, "--no-blender"]
        argv += [flag for flag, on in (("--no-enhance", settings.enhance), ("--no-trim", settings.trim),
                                       ("--no-dense", settings.dense)) if not on]
        argv += ["--dense-quality", settings.dense_quality]
        return self.start_job(context, child_process_work(argv), "Pipeline")

    def finish(self, context, result):
        settings = self  # the options of this run (execute filled what the call did not give)
        steps = result.get("steps", {})
        surface = steps.get("surface", {})
        if not surface.get("textured_mesh"):
            self.report({"ERROR"}, "Pipeline: finished without a textured mesh")
            return {"CANCELLED"}
        out = Path(result["out"])
        # The report's pictures of this step as the CLI's Blender stage makes them.
        options = PipelineOptions(recolour=settings.recolour, recolour_options=RecolourOptions(
            picture=str(out / PICTURES / "colour_cast.png")))
        try:
            scene = add_model(out / "workspace", Path(surface["textured_mesh"]), out, options, Progress(),
                              context.scene, renders=out / PICTURES)
        except Exception as error:  # reported: Blender keeps running, the files stay on disk
            report_error(self, f"Pipeline: the model was made in {out} but not imported", error)
            return {"CANCELLED"}
        for warning in scene["warnings"]:
            self.report({"WARNING"}, f"Pipeline: {warning}")
        for path, error in scene.pop("errors"):
            report_error(self, f"Pipeline: the model is in the scene, but {path} was not written", error)
        steps["blender"] = scene
        # The child's figures with this step added: the summary.json the CLI writes.
        summary = {key: value for key, value in result.items() if key != "stage"}
        write_summary(out, summary)
        try:
            write_report(out, summary, list(steps))
        except Exception as error:  # the model is in; only the page is missing
            report_error(self, f"Pipeline: {out / 'report.html'} not written", error)
        reconstruct = steps["reconstruct"]
        files = ", ".join(scene[key] for key in ("blend", "glb") if key in scene) or "no file written"
        self.report({"INFO"}, f"Pipeline: {reconstruct['registered']}/{reconstruct['images']} photos "
                              f"registered, {reconstruct['points']} points, {scene['mesh_faces']} faces; {files}")
        return {"FINISHED"}


def draw(layout, context):
    settings = context.scene.uw.pipeline
    layout.prop(settings, "images_dir")
    layout.prop(settings, "out_dir")
    row = layout.row(align=True)
    row.prop(settings, "enhance", toggle=True)
    row.prop(settings, "trim", toggle=True)
    row.prop(settings, "recolour", toggle=True)
    row = layout.row(align=True)
    row.prop(settings, "dense")
    sub = row.row()
    sub.enabled = settings.dense
    sub.prop(settings, "dense_quality", text="")
    row = layout.row(align=True)
    row.prop(settings, "mesh_depth")
    row.prop(settings, "page_size", text="")
    layout.operator(UW_OT_run_pipeline.bl_idname, icon="PLAY")


with_arguments(UW_OT_run_pipeline, UW_PG_pipeline,
               ("images_dir", "out_dir", "enhance", "dense", "dense_quality", "trim", "recolour", "mesh_depth",
                "page_size"))

classes = (UW_PG_pipeline, UW_OT_run_pipeline)
