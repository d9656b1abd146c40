"""The one ordered list of the pipeline's stages, and what a run with given options runs.

The command line, the resume records, the panel's stage rows and the report all take the
stages from :data:`STAGES`; each stage's work is one function, ``run_<stage>`` (``run_enhance``,
``run_reconstruct``, ``run_dense``, ``run_surface``, ``run_blender``, ``run_web``), which
``run._stage_works`` calls on the run's folders.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ..blender.scene import SHADING_CHOICES
from ..blender.web import WebOptions
from ..dense.stage import DenseOptions
from ..enhance.options import EnhanceOptions
from ..options import option
from ..executor import ClusterOptions
from ..reconstruct.sfm import ReconstructOptions
from ..recolour.options import RecolourOptions
from ..surface.build import SurfaceOptions


@dataclass(frozen=True)
class Stage:
    name: str
    title: str      # the report's heading
    share: float    # of the pipeline's progress bar (measured on the sample, roughly)
    command: str | None  # its own CLI sub-command (None: it runs only inside ``pipeline``)
    owns: tuple = ()     # files (globs in the output folder) it writes anew: gone before it runs again


STAGES = (
    Stage("enhance", "Enhancement", 0.05, "enhance"),
    Stage("reconstruct", "Reconstruction (sparse)", 0.35, "reconstruct"),
    Stage("dense", "Depth maps and fusion", 0.30, "dense"),
    Stage("surface", "Surface: mesh, trim, texture", 0.18, "surface", owns=("workspace/textured/*.*",)),
    Stage("blender", "Blender scene, recolouring, export", 0.09, None, owns=("model.blend", "model.glb")),
    Stage("web", "Web export", 0.03, None, owns=("model_web.glb",)),
)
STAGE_NAMES = tuple(stage.name for stage in STAGES)
TITLES = {stage.name: stage.title for stage in STAGES}
OWNS = {stage.name: stage.owns for stage in STAGES}

@dataclass
class PipelineOptions:
    """Which stages run, and each stage's options."""

    enhance: bool = option(True, "enhance the photos first (Adams local enhancement by default)",
                           flag="--enhance", panel="main", label="Enhance")
    dense: bool = option(True, "depth maps per photo, fused: the mesh gets the scene's real shape (off: the "
                               "sparse points, fast)", flag="--dense", panel="main", label="Dense Surface")
    trim: bool = option(True, "delete the mesh's extrapolated cocoon", flag="--trim", panel="main",
                        label="Trim Cocoon")
    recolour: bool = option(True, "remove the global colour cast of the textures (grey world)", flag="--recolour",
                            panel="main", label="Recolour Textures")
    export_glb: bool = option(True, "also save model.glb", flag="--glb")
    blender: bool = option(True, "build model.blend (off: stop after the textured mesh; needs no bpy)",
                           flag="--blender")
    web: bool = option(False, "also model_web.glb for a web viewer: a face budget, smaller pages, Draco geometry",
                       flag="--web")
    shading: str = option("principled", "the model's material: Principled BSDF with the photos as base colour "
                                        "(lit, no shine), or unlit (the photos' own colours whatever the lights; "
                                        "KHR_materials_unlit in the .glb)",
                          choices=SHADING_CHOICES, panel="advanced", label="Shading")
    from_stage: str | None = None   # run this stage and every later one even when up to date
    until_stage: str | None = None  # stop after this stage
    enhance_options: EnhanceOptions = dataclasses.field(default_factory=EnhanceOptions)
    reconstruct_options: ReconstructOptions = dataclasses.field(default_factory=ReconstructOptions)
    dense_options: DenseOptions = dataclasses.field(default_factory=DenseOptions)
    surface_options: SurfaceOptions = dataclasses.field(default_factory=SurfaceOptions)
    recolour_options: RecolourOptions = dataclasses.field(default_factory=RecolourOptions)
    web_options: WebOptions = dataclasses.field(default_factory=WebOptions)
    # Where the work runs, not what it makes: in no stage's record.
    cluster_options: ClusterOptions = dataclasses.field(default_factory=ClusterOptions)


def surface_of(options: PipelineOptions) -> SurfaceOptions:
    """The surface stage's options as this run uses them: the dense cloud when the dense stage
    runs, no trim when the trim is off."""
    return dataclasses.replace(options.surface_options, use_dense=options.dense,
                               trim=options.surface_options.trim if options.trim else None)


def planned_stages(options: PipelineOptions) -> list:
    """[(stage, what its record compares)] of a run with ``options``, in run order."""
    stages = []
    if options.enhance:
        stages.append(("enhance", options.enhance_options))
    stages.append(("reconstruct", {"options": options.reconstruct_options, "enhanced": options.enhance}))
    if options.dense:
        stages.append(("dense", options.dense_options))
    stages.append(("surface", surface_of(options)))
    if options.blender:
        stages.append(("blender", {"recolour": options.recolour, "recolour_options": options.recolour_options,
                                   "export_glb": options.export_glb, "shading": options.shading}))
        if options.web:
            stages.append(("web", options.web_options))
    return stages


# The dense stage writes the workspace's stereo/*.cfg afresh (undistortion wrote them first).
_REWRITES = {"dense": ["workspace/dense/stereo/*.cfg"]}


def resume_stages(options: PipelineOptions) -> list:
    """The stages of a run with ``options`` as :class:`.resume.Resume` takes them."""
    return [(name, _as_record(what), _REWRITES.get(name, ())) for name, what in planned_stages(options)]


def _as_record(value):
    """Options (dataclasses, nested) as plain data for a stage record."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    if isinstance(value, dict):
        return {key: _as_record(item) for key, item in value.items()}
    return value
