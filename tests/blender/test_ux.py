"""Issue 15: the extension as Blender users expect it (tooltips, sub-panels, File > Import,
operator arguments, coloured points). Background Blender: no window, so the panels draw
into a recording layout."""

import re

import pytest

from tests.blender.recording_layout import RecordingLayout, drawn

# A tooltip says what a number means: a range or unit in its words.
UNIT_OR_RANGE = re.compile(r"\d|pixel|fraction|spacing|texel|keypoint|photo|tiles|neighbours|rounds|multiple", re.I)


def extension_classes():
    """Every class the extension registers, with its properties' RNA (an operator's own
    properties are on its RNA type, not on the Python class)."""
    import bpy

    from uw_photogrammetry import operators
    from uw_photogrammetry.operators import properties
    classes = [cls for module in (operators.common,) + operators.STAGE_MODULES for cls in module.classes]
    classes += [cls for cls in getattr(operators, "EXTRA_CLASSES", ())]
    found = []
    for cls in classes:
        if issubclass(cls, bpy.types.Operator):
            category, name = cls.bl_idname.split(".")
            found.append((cls.bl_idname, getattr(getattr(bpy.ops, category), name).get_rna_type()))
        elif hasattr(cls, "bl_rna") and issubclass(cls, (bpy.types.PropertyGroup, bpy.types.AddonPreferences)):
            found.append((cls.__name__, cls.bl_rna))
    found.append(("UW_PG_settings", properties._settings_class.bl_rna))
    found.append(("Scene", bpy.types.Scene.bl_rna))
    return found


def test_every_property_and_operator_has_a_one_line_tooltip(extension):
    import bpy
    problems, seen = [], 0
    builtin = {p.identifier for base in (bpy.types.PropertyGroup, bpy.types.AddonPreferences)
               for p in base.bl_rna.properties}  # Blender's own (name, bl_idname)

    def check(where, text):
        if not text.strip():
            problems.append(f"{where}: no tooltip")
        elif re.search(r"\s\s|\n|\t", text):
            problems.append(f"{where}: raw whitespace in {text!r}")

    for owner, rna in extension_classes():
        if owner.startswith("uw."):
            check(owner, rna.description)
        for prop in rna.properties:
            if prop.identifier in builtin or (owner == "Scene" and prop.identifier != "uw"):
                continue
            seen += 1
            where = f"{owner}.{prop.identifier}"
            check(where, prop.description)
            if prop.type == "ENUM":
                for item in prop.enum_items:
                    check(f"{where}['{item.identifier}']", item.description)
            if prop.type in ("INT", "FLOAT") and not UNIT_OR_RANGE.search(prop.description):
                problems.append(f"{where}: a number without its unit or range: {prop.description!r}")
    assert seen > 60
    assert not problems, "\n".join(problems)


def panel_tree():
    """The extension's panels, parents before children, as (class, depth)."""
    import bpy
    panels = {cls.bl_idname: cls for cls in bpy.types.Panel.__subclasses__()
              if getattr(cls, "bl_idname", "").startswith("UW_PT") and getattr(bpy.types, cls.bl_idname, None)}
    children = {}
    for cls in sorted(panels.values(), key=lambda c: getattr(c, "bl_order", 0)):
        children.setdefault(getattr(cls, "bl_parent_id", ""), []).append(cls)
    tree = []

    def walk(parent, depth):
        for cls in children.get(parent, ()):
            tree.append((cls, depth))
            walk(cls.bl_idname, depth + 1)

    walk("", 0)
    return tree


def described(row):
    import bpy
    if row["kind"] == "label":
        return f'"{row["text"]}"'
    if row["kind"] == "operator":
        category, name = row["identifier"].split(".")
        label = row["text"] or getattr(getattr(bpy.ops, category), name).get_rna_type().name
        return f"[{label}] `{row['identifier']}`"
    return f"{row['text']} `{row['identifier']}`"


def redo_lines():
    """docs/panel.md's list of which operators Adjust Last Operation (F9) can re-run, from
    their bl_options and JobOperator.no_redo_reason."""
    from uw_photogrammetry import operators
    from uw_photogrammetry.operators.jobs import JobOperator
    lines = ["", "## Adjust Last Operation (F9)", "",
             "Written by the same test, from each operator's `bl_options` and `no_redo_reason`. The redo",
             "panel is Undo, then the operator again with the changed arguments; a background job runs",
             "in the foreground then (operators/jobs.py JobOperator), or refuses with its reason.", ""]
    for module in operators.SHARED_MODULES + operators.STAGE_MODULES:
        for cls in module.classes:
            if not hasattr(cls, "bl_idname") or "." not in cls.bl_idname:
                continue
            options = getattr(cls, "bl_options", set())
            if not {"REGISTER", "UNDO"} <= options:
                redo = "no redo panel (not an Undo step: it changes files or nothing, not the scene)"
            elif issubclass(cls, JobOperator) and cls.no_redo_reason:
                redo = f"refused: {cls.no_redo_reason}"
            elif issubclass(cls, JobOperator):
                redo = "yes (the job re-runs in the foreground: seconds)"
            else:
                redo = "yes"
            lines.append(f"- `{cls.bl_idname}`: {redo}")
    return lines


def test_sub_panels_per_stage_in_pipeline_order_with_closed_advanced(empty_blend):
    import bpy

    from uw_photogrammetry import operators
    from tests.helpers import ROOT
    context = bpy.context
    tree = panel_tree()
    (root, _), *rest = tree
    assert root.bl_idname == "UW_PT_main" and root.bl_label == "Underwater"
    stages = [cls for cls, depth in rest if depth == 1]
    assert [cls.bl_idname for cls in stages] == [f"UW_PT_{m.__name__.rsplit('.', 1)[-1]}"
                                                 for m in operators.STAGE_MODULES]
    advanced = [cls for cls, depth in rest if depth == 2]
    assert advanced and all(cls.bl_label == "Advanced" and "DEFAULT_CLOSED" in cls.bl_options for cls in advanced)

    lines = ["# The sidebar's panels", "",
             "Written by `tests/blender/test_ux.py` (background Blender, default settings): the panel tree",
             "and what each panel draws, in order. Closed panels are marked.", ""]
    main_props = 0
    for cls, depth in tree:
        closed = " (closed)" if "DEFAULT_CLOSED" in getattr(cls, "bl_options", ()) else ""
        lines.append(f"{'  ' * depth}- **{cls.bl_label}**{closed} `{cls.bl_idname}`")
        for row in drawn(cls, context):
            lines.append(f"{'  ' * (depth + 1)}- {described(row)}")
            main_props += row["kind"] == "prop" and not closed
    lines += redo_lines()
    (ROOT / "docs" / "panel.md").write_text("\n".join(lines) + "\n")
    assert main_props <= 35  # the single panel of six boxes drew 55 at once with these settings

    # Every setting is drawn somewhere, with the alternative branches switched on too.
    settings = context.scene.uw
    shown = set()
    for switch in (lambda: None, lambda: (setattr(settings.enhance, "method", "noise-aware"),
                                          setattr(settings.enhance, "group", "pattern"),
                                          setattr(settings.reconstruct, "matcher", "sequential"),
                                          setattr(settings.reconstruct, "last_summary", "x"))):
        switch()
        for cls, _ in tree:
            shown |= {(row["owner"], row["identifier"]) for row in drawn(cls, context) if row["kind"] == "prop"}
    for module in operators.STAGE_MODULES:
        for prop in module.Settings.bl_rna.properties:
            if prop.identifier not in ("rna_type", "name", "last_summary"):
                assert (module.Settings.__name__, prop.identifier) in shown, prop.identifier


POINT_RGB = (230, 40, 20)


@pytest.fixture
def red_model(tmp_path):
    """A small synthetic COLMAP model (pycolmap) whose points are all POINT_RGB."""
    from uw_addon import deps
    pycolmap = deps.pycolmap()
    options = pycolmap.SyntheticDatasetOptions()
    options.num_rigs, options.num_frames_per_rig, options.num_points3D = 1, 3, 400
    reconstruction = pycolmap.synthesize_dataset(options)
    for point in reconstruction.points3D.values():
        point.color = POINT_RGB
    reconstruction.write_binary(str(tmp_path))
    return tmp_path


def test_points_are_coloured_in_solid_view_and_in_sub_collections(empty_blend, red_model, tmp_path):
    import numpy as np
    bpy = empty_blend
    assert bpy.ops.uw.import_colmap(directory=str(red_model), point_size=0.05) == {"FINISHED"}
    (collection,) = [c for c in bpy.data.collections if "uw_source" in c]
    children = {child.name: child for child in collection.children}
    cameras, points = children[f"{collection.name} cameras"], children[f"{collection.name} points"]
    assert {o.get("uw_role") for o in cameras.objects} == {"camera"} and len(cameras.objects) == 3
    (cloud,) = points.objects
    colours = cloud.data.color_attributes
    assert colours.active_color_name == "Col"
    assert colours[colours.render_color_index].name == "Col"
    shading = bpy.context.scene.display.shading
    assert shading.color_type == "VERTEX"  # "Attribute" in Solid view's menu

    # Workbench (what Solid view draws) renders the points in their colour.
    scene = bpy.context.scene
    scene.render.engine = "BLENDER_WORKBENCH"
    shading.light = "FLAT"
    scene.view_settings.view_transform = "Standard"
    scene.render.film_transparent = True
    scene.render.resolution_percentage = 10
    scene.render.filepath = str(tmp_path / "solid.png")
    bpy.ops.render.render(write_still=True)
    image = bpy.data.images.load(str(tmp_path / "solid.png"))
    pixels = np.array(image.pixels[:], np.float32).reshape(-1, 4)
    covered = pixels[pixels[:, 3] > 0.99, :3]
    assert len(covered) > 20, len(covered)
    expected = np.array(POINT_RGB) / 255.0
    assert np.abs(np.median(covered, axis=0) - expected).max() < 0.03, np.median(covered, axis=0)


def test_file_import_menu_imports_a_real_model_with_its_options(empty_blend, datasets):
    import bpy as _bpy
    bpy = empty_blend
    from uw_photogrammetry.operators import import_model
    context = bpy.context
    ours = [draw for draw in bpy.types.TOPBAR_MT_file_import._dyn_ui_initialize()
            if getattr(draw, "__module__", "").startswith("uw_photogrammetry")]
    assert len(ours) == 1
    rows = []
    ours[0](type("Menu", (), {"layout": RecordingLayout(rows)})(), context)
    assert [(r["identifier"], r["text"]) for r in rows] == [("uw.import_colmap_file", "COLMAP Model (.bin/.txt)")]

    # The file browser's side panel draws every import option.
    operator_type = bpy.ops.uw.import_colmap_file.get_rna_type()
    defaults = {p.identifier: getattr(p, "default", "") for p in operator_type.properties}
    rows = []
    fake = type("Operator", (), dict(defaults, layout=RecordingLayout(rows), bl_rna=operator_type))()
    import_model.UW_OT_import_colmap_file.draw(fake, context)
    drawn_options = {r["identifier"] for r in rows if r["kind"] == "prop"}
    assert drawn_options == {"import_cameras", "import_photos", "image_planes", "image_plane_depth", "animate",
                             "import_points", "point_size", "import_meshes", "images_dir", "undistort",
                             "undistort_dir"}

    # A binary model, picked by one of its files: cameras with photos on planes 0.5 in front, no points.
    model = datasets / "sbcv_colmap_examples_sceaux" / "colmap_example_model_bin"
    assert bpy.ops.uw.import_colmap_file(filepath=str(model / "cameras.bin"), import_points=False,
                                         images_dir=str(datasets / "sceaux_castle" / "images"),
                                         image_planes=True, image_plane_depth=0.5) == {"FINISHED"}
    (collection,) = [c for c in bpy.data.collections if "uw_source" in c]
    objects = list(collection.all_objects)
    cameras = [o for o in objects if o.get("uw_role") == "camera"]
    planes = [o for o in objects if o.get("uw_role") == "image_plane"]
    assert len(cameras) == 11 and not [o for o in objects if o.get("uw_role") == "points"]
    assert len(planes) == 11 and {p.parent.name for p in planes} == {c.name for c in cameras}
    for plane in planes:
        local = [plane.parent.matrix_world.inverted() @ (plane.matrix_world @ v.co) for v in plane.data.vertices]
        assert all(abs(v.z + 0.5) < 1e-5 for v in local), local
        assert plane.active_material.node_tree.nodes["Image Texture"].image is not None
    # Planes fill the camera's view: its corners project onto the frame's corners.
    from bpy_extras.object_utils import world_to_camera_view
    from uw_addon.blender.import_scene import use_camera
    camera = cameras[0]
    (plane,) = [p for p in planes if p.parent == camera]
    use_camera(camera, context.scene)
    projected = sorted((round(v.x, 4), round(v.y, 4)) for v in (
        world_to_camera_view(context.scene, camera, plane.matrix_world @ w.co) for w in plane.data.vertices))
    assert projected == [(0.0, 0.0), (0.0, 1.0), (1.0, 0.0), (1.0, 1.0)], projected

    # A text model: points only, at the point size asked.
    bpy.ops.wm.read_homefile(use_empty=True)
    text_file = datasets / "statue_of_liberty_colmap" / "sparse" / "0" / "cameras.txt"
    assert bpy.ops.uw.import_colmap_file(filepath=str(text_file), import_cameras=False,
                                         point_size=0.02) == {"FINISHED"}
    (collection,) = [c for c in _bpy.data.collections if "uw_source" in c]
    roles = [o.get("uw_role") for o in collection.all_objects]
    assert roles == ["points"], roles
    (cloud,) = collection.all_objects
    modifier = cloud.modifiers["Point Display"]
    assert modifier[modifier.node_group.interface.items_tree["Radius"].identifier] == pytest.approx(0.02)


def test_preferences_give_the_output_folder_workers_and_the_kept_log(empty_blend, tmp_path):
    import cv2
    import numpy as np
    bpy = empty_blend
    from uw_photogrammetry.operators import preferences as prefs_module
    assert prefs_module.preferences().output_dir == ""  # registered by hand: the defaults
    addon = bpy.context.preferences.addons.new()  # what enabling the extension makes
    addon.module = prefs_module.ROOT_PACKAGE
    try:
        prefs = addon.preferences
        assert prefs is not None and prefs_module.preferences() == prefs
        prefs.output_dir, prefs.workers, prefs.keep_colmap_log = str(tmp_path / "out"), 1, True
        photos = tmp_path / "photos"
        photos.mkdir()
        rng = np.random.default_rng(0)
        cv2.imwrite(str(photos / "a.jpg"), (rng.random((60, 80, 3)) * 255).astype(np.uint8))
        # No output folder and Workers 0: the preferences' folder and number.
        assert bpy.context.scene.uw.enhance.jobs == 0
        assert bpy.ops.uw.enhance_images(input_dir=str(photos)) == {"FINISHED"}
        enhanced = tmp_path / "out" / "enhanced"
        assert (enhanced / "a.jpg").is_file()
        log = (enhanced / "enhance.log").read_text()
        assert "1/1 a.jpg" in log, log  # the child's whole log, its progress included
        from uw_photogrammetry.operators.enhance import enhance_argv
        argv = enhance_argv(bpy.context.scene.uw.enhance, prefs_module.preferences().workers)
        assert argv[argv.index("--jobs") + 1] == "1"

        # The stage's panel offers its output folder and, now that there is one, its log.
        bpy.context.scene.uw.enhance.output_dir = str(enhanced)
        stage = next(cls for cls, _ in panel_tree() if cls.bl_idname == "UW_PT_enhance")
        buttons = [(r["identifier"], r["text"]) for r in drawn(stage, bpy.context) if r["kind"] == "operator"]
        assert ("uw.open_folder", "") in buttons and ("uw.open_folder", "Log") in buttons
    finally:
        bpy.context.preferences.addons.remove(addon)
    with pytest.raises(RuntimeError, match="does not exist"):
        bpy.ops.uw.open_folder(path=str(tmp_path / "nothing"))


def test_every_option_the_registry_puts_in_a_panel_is_drawn_there(empty_blend):
    """The option registry's ``panel`` ("main" or "advanced") is where the panel draws the option,
    in one of the states its layout depends on (the enhance method, its viewpoint grouping, the
    matcher)."""
    import bpy

    from uw_addon.enhance.options import EnhanceOptions
    from uw_addon.options import panel_options
    from uw_addon.recolour.options import RecolourOptions
    from uw_addon.reconstruct.reproj_filter import FilterOptions
    from uw_addon.reconstruct.sfm import ReconstructOptions
    from uw_addon.trim.cocoon import TrimOptions
    from uw_photogrammetry.operators import reconstruct
    context = bpy.context
    panels = {cls.bl_idname: cls for cls, _ in panel_tree()}
    settings = context.scene.uw
    shown = {}  # (settings group, panel) -> properties drawn in any state
    for method, group, matcher in (("adams", "subfolder", "exhaustive"), ("noise-aware", "pattern", "sequential")):
        settings.enhance.method, settings.enhance.group, settings.reconstruct.matcher = method, group, matcher
        for stage in ("enhance", "reconstruct", "trim", "recolour"):
            for panel, idname in (("main", f"UW_PT_{stage}"), ("advanced", f"UW_PT_{stage}_advanced")):
                if idname in panels:
                    shown.setdefault((stage, panel), set()).update(
                        row["identifier"] for row in drawn(panels[idname], context) if row["kind"] == "prop")
    checked = 0
    for stage, cls, rename in (("enhance", EnhanceOptions, {}), ("recolour", RecolourOptions, {}),
                               ("trim", TrimOptions, {}), ("reconstruct", ReconstructOptions, {}),
                               ("reconstruct", FilterOptions, {v: k for k, v in reconstruct.FILTER_OPTIONS.items()})):
        for panel in ("main", "advanced"):
            for name in panel_options(cls, panel):
                assert rename.get(name, name) in shown[(stage, panel)], (stage, panel, name)
                checked += 1
    assert checked >= 25
