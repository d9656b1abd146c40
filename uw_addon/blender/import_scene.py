"""Building Blender data from an :class:`~uw_addon.import_model.plan.ImportPlan` (main thread only).

Everything goes into one new collection (cameras and points in sub-collections of
it); if anything fails, every datablock made so far is removed again, so a failed
import leaves the file as it was.
Points are a vertex-only mesh shown through a Geometry Nodes modifier that extrudes
each vertex into a small cube (works in background mode, unlike GPU draw handlers,
and renders). Cubes, not "Mesh to Points": Solid view (Workbench) colours only
meshes by their colour attribute, a point cloud stays grey (bpy 5.0.1, measured);
and extrusion keeps the mesh's active colour attribute, which instancing or
realizing drops (the evaluated mesh then has none and shows black).
``bpy`` is imported inside the functions: the core stays importable without it.
"""

from __future__ import annotations

import numpy as np

from ..import_model.plan import continuous_quaternions
from .mesh import mesh_from_arrays
from .session import removed_on_error

POINTS_NODE_GROUP = "UW Point Cubes"
POINTS_MATERIAL = "UW Point Colour"


def build(plan, options, scene=None) -> dict:
    """Create the plan's collection, cameras, points and meshes; return the figures."""
    import bpy  # lazy: the core imports without Blender
    with removed_on_error():
        return _build(bpy, plan, options, scene or bpy.context.scene)


def _build(bpy, plan, options, scene) -> dict:
    from mathutils import Matrix  # lazy: the core imports without Blender

    collection = bpy.data.collections.new(plan.name)
    collection["uw_source"] = plan.source
    scene.collection.children.link(collection)
    parts = {}

    def add_object(name, data, role):
        obj = bpy.data.objects.new(name, data)
        obj["uw_role"] = role
        holder = collection
        part = {"camera": "cameras", "image_plane": "cameras", "points": "points"}.get(role)
        if part:  # one sub-collection each: hidden or shown at once
            holder = parts.get(part)
            if holder is None:
                holder = parts[part] = bpy.data.collections.new(f"{plan.name} {part}")
                collection.children.link(holder)
        holder.objects.link(obj)
        return obj

    extent = plan.extent
    known_images = {img.filepath: img for img in bpy.data.images}
    camera_objects = []
    for cam in plan.cameras if getattr(options, "import_cameras", True) else ():
        data = bpy.data.cameras.new(cam.name)
        _set_intrinsics(data, cam.intrinsics, extent)
        obj = add_object(cam.name, data, "camera")
        obj.matrix_world = Matrix(cam.matrix_world.tolist())
        obj["colmap_image_name"] = cam.camera.name
        obj["colmap_width"] = cam.width
        obj["colmap_height"] = cam.height
        obj["colmap_image_id"] = cam.image_id
        obj["colmap_camera_id"] = cam.camera_id
        obj["colmap_model"] = cam.model
        obj["colmap_pinhole"] = [cam.camera.fx, cam.camera.fy, cam.camera.cx, cam.camera.cy]
        if cam.photo:
            image = known_images.get(cam.photo)
            if image is None:
                # Loading is lazy: pixels are read when the photo is first shown.
                image = bpy.data.images.load(cam.photo, check_existing=False)
                known_images[cam.photo] = image
            data.show_background_images = True
            background = data.background_images.new()
            background.image = image
            background.frame_method = "STRETCH"  # a resized photo still fills the frame exactly
            background.alpha = 0.8
            if getattr(options, "image_planes", False):
                depth = getattr(options, "image_plane_depth", None) or extent * 0.1
                _image_plane(bpy, cam, image, depth, obj, add_object)
        camera_objects.append(obj)

    points = 0
    if plan.points is not None:
        p = plan.points
        mesh = mesh_from_arrays(f"{plan.name} points", p.xyz, point_colors=p.rgb,
                                point_attributes={"error": p.error, "track_length": p.track_length})
        _show_points(bpy, add_object(f"{plan.name} points", mesh, "points"), options, extent)
        points = len(p)

    meshes = []
    for m in plan.meshes:
        ply = m.ply
        as_points = m.role == "points" or ply.faces is None
        mesh = mesh_from_arrays(m.name, ply.vertices, None if as_points else ply.faces,
                                point_colors=ply.colors, point_attributes=m.point_attributes)
        obj = add_object(m.name, mesh, "points" if as_points else "mesh")
        if as_points:
            _show_points(bpy, obj, options, extent)
        meshes.append({"name": m.name, "file": str(ply.path), "vertices": len(ply.vertices),
                       "faces": 0 if as_points else len(ply.faces)})

    if options.animate and camera_objects:
        _camera_path(bpy, plan, camera_objects, collection, scene)

    if camera_objects and scene.camera is None:
        use_camera(camera_objects[0], scene)
    if "points" in parts:
        show_colour_attributes(scene)
    return {"collection": collection.name, "cameras": len(camera_objects), "points": points,
            "meshes": meshes, "warnings": list(plan.warnings)}


def use_camera(obj, scene) -> None:
    """Make ``obj`` the scene camera, with the render size and pixel aspect it needs."""
    scene.camera = obj
    scene.render.resolution_x = int(obj["colmap_width"])
    scene.render.resolution_y = int(obj["colmap_height"])
    scene.render.resolution_percentage = 100
    aspect = obj.data.get("uw_pixel_aspect", (1.0, 1.0))
    scene.render.pixel_aspect_x, scene.render.pixel_aspect_y = aspect[0], aspect[1]


def _image_plane(bpy, cam, image, depth, camera_object, add_object):
    """The photo on a plane ``depth`` in front of its camera, filling the camera's view
    exactly (pinhole: the image corners through fx, fy, cx, cy), parented to the camera."""
    c = cam.camera
    # Camera-local corners: Blender cameras look down -Z with +Y up; image rows go down.
    left, right = -c.cx / c.fx * depth, (cam.width - c.cx) / c.fx * depth
    top, bottom = c.cy / c.fy * depth, -(cam.height - c.cy) / c.fy * depth
    corners = np.array([[left, bottom, -depth], [right, bottom, -depth],
                        [right, top, -depth], [left, top, -depth]], np.float32)
    mesh = mesh_from_arrays(f"{cam.name} photo", corners, np.array([[0, 1, 2, 3]]))
    mesh.uv_layers.new(name="UVMap").data.foreach_set(
        "uv", np.array([0, 0, 1, 0, 1, 1, 0, 1], np.float32))
    mesh.materials.append(_photo_material(bpy, image))
    obj = add_object(f"{cam.name} photo", mesh, "image_plane")
    obj.parent = camera_object  # the plane follows its camera
    return obj


def _photo_material(bpy, image):
    """An unlit material showing ``image`` (the photo looks as taken, whatever the lights)."""
    material = bpy.data.materials.new(f"UW Photo {image.name}")
    nodes, links = material.node_tree.nodes, material.node_tree.links
    nodes.clear()
    texture = nodes.new("ShaderNodeTexImage")
    texture.image = image
    emission = nodes.new("ShaderNodeEmission")
    output = nodes.new("ShaderNodeOutputMaterial")
    links.new(texture.outputs["Color"], emission.inputs["Color"])
    links.new(emission.outputs["Emission"], output.inputs["Surface"])
    return material


def show_colour_attributes(scene) -> None:
    """Solid shading by colour attribute ("Attribute" in the UI, ``'VERTEX'`` in the API), in
    the scene's own display settings (Workbench renders) and every 3D viewport open: the
    points show their colours in Solid view. Meshes without a colour attribute stay grey
    there (measured); Material Preview still shows textures."""
    import bpy  # lazy: the core imports without Blender
    scene.display.shading.color_type = "VERTEX"
    window_manager = bpy.context.window_manager
    for window in window_manager.windows if window_manager else ():
        for area in window.screen.areas:
            if area.type == "VIEW_3D":
                area.spaces.active.shading.color_type = "VERTEX"


def _set_intrinsics(data, intrinsics, extent):
    data.type = "PERSP"
    data.sensor_fit = intrinsics.sensor_fit
    data.sensor_width = intrinsics.sensor_width
    data.sensor_height = intrinsics.sensor_height
    data.lens = intrinsics.lens
    data.shift_x = intrinsics.shift_x
    data.shift_y = intrinsics.shift_y
    data.clip_start = extent * 1e-4
    data.clip_end = extent * 100.0
    data.display_size = extent * 0.03
    data["uw_pixel_aspect"] = [intrinsics.pixel_aspect_x, intrinsics.pixel_aspect_y]


def _show_points(bpy, obj, options, extent):
    """Show a vertex-only mesh as coloured points (viewport and render), its colour
    attribute the active and the rendered one (what Solid view's Attribute colour shows)."""
    colours = obj.data.color_attributes
    if colours.active_color is not None:
        colours.render_color_index = colours.active_color_index
    group = bpy.data.node_groups.get(POINTS_NODE_GROUP) or _points_node_group(bpy)
    modifier = obj.modifiers.new("Point Display", "NODES")
    modifier.node_group = group
    radius_socket = group.interface.items_tree["Radius"].identifier
    modifier[radius_socket] = float(options.point_radius or extent * 1e-3)


def _points_node_group(bpy):
    material = bpy.data.materials.get(POINTS_MATERIAL)
    if material is None:
        material = bpy.data.materials.new(POINTS_MATERIAL)
        nodes = material.node_tree.nodes
        attribute = nodes.new("ShaderNodeAttribute")
        attribute.attribute_name = "Col"
        shader = nodes.get("Principled BSDF")
        material.node_tree.links.new(attribute.outputs["Color"], shader.inputs["Base Color"])
    group = bpy.data.node_groups.new(POINTS_NODE_GROUP, "GeometryNodeTree")
    group.interface.new_socket("Geometry", in_out="INPUT", socket_type="NodeSocketGeometry")
    radius = group.interface.new_socket("Radius", in_out="INPUT", socket_type="NodeSocketFloat")
    radius.default_value, radius.min_value = 0.01, 0.0
    group.interface.new_socket("Geometry", in_out="OUTPUT", socket_type="NodeSocketGeometry")
    nodes, links = group.nodes, group.links
    inputs, outputs = nodes.new("NodeGroupInput"), nodes.new("NodeGroupOutput")
    # A cube of side 2 x Radius centred on each point: shift to a corner, then extrude
    # the vertex along X (an edge), that edge along Y (a square), the square along Z
    # (five faces: the extruded square moves, its bottom stays open).
    side = nodes.new("ShaderNodeMath")
    side.operation = "MULTIPLY"
    side.inputs[1].default_value = 2.0
    links.new(inputs.outputs["Radius"], side.inputs[0])
    corner = nodes.new("ShaderNodeMath")
    corner.operation = "MULTIPLY"
    corner.inputs[1].default_value = -1.0
    links.new(inputs.outputs["Radius"], corner.inputs[0])
    shift = nodes.new("ShaderNodeCombineXYZ")
    for axis in "XYZ":
        links.new(corner.outputs[0], shift.inputs[axis])
    to_corner = nodes.new("GeometryNodeSetPosition")
    links.new(inputs.outputs["Geometry"], to_corner.inputs["Geometry"])
    links.new(shift.outputs[0], to_corner.inputs["Offset"])
    geometry, selection = to_corner.outputs["Geometry"], None
    for mode, axis, new_part in (("VERTICES", "X", "Side"), ("EDGES", "Y", "Side"), ("FACES", "Z", None)):
        extrude = nodes.new("GeometryNodeExtrudeMesh")
        extrude.mode = mode
        offset = nodes.new("ShaderNodeCombineXYZ")
        links.new(side.outputs[0], offset.inputs[axis])
        links.new(geometry, extrude.inputs["Mesh"])
        links.new(offset.outputs[0], extrude.inputs["Offset"])
        if selection is not None:
            links.new(selection, extrude.inputs["Selection"])
        if "Individual" in extrude.inputs:
            extrude.inputs["Individual"].default_value = False
        geometry = extrude.outputs["Mesh"]
        selection = extrude.outputs[new_part] if new_part else None
    set_material = nodes.new("GeometryNodeSetMaterial")
    set_material.inputs["Material"].default_value = material
    links.new(geometry, set_material.inputs["Geometry"])
    links.new(set_material.outputs["Geometry"], outputs.inputs["Geometry"])
    return group


def _new_fcurve(action, obj, path: str, index: int):
    """An F-curve of ``action`` on ``obj``: slotted actions (Blender 4.4+; 5.0 removed
    ``action.fcurves``) or the legacy list of 4.2 and 4.3, which the manifest allows."""
    if hasattr(action, "fcurve_ensure_for_datablock"):
        return action.fcurve_ensure_for_datablock(obj, path, index=index)
    return action.fcurves.new(path, index=index)


def _camera_path(bpy, plan, camera_objects, collection, scene):
    """One camera keyed through every pose in image-name order (one frame per photo).

    Keys are quaternions of one continuous sign (so each step turns the short way),
    written into the F-curves in bulk.
    """
    first = camera_objects[0]
    data = first.data.copy()
    data.background_images.clear()
    obj = bpy.data.objects.new(f"{plan.name} camera path", data)
    obj["uw_role"] = "camera_path"
    for key in ("colmap_width", "colmap_height"):
        obj[key] = first[key]
    collection.objects.link(obj)
    obj.rotation_mode = "QUATERNION"
    poses = [cam.matrix_world.decompose() for cam in camera_objects]
    locations = np.array([location for location, _rotation, _scale in poses])
    rotations = continuous_quaternions([rotation for _location, rotation, _scale in poses])
    action = bpy.data.actions.new(f"{plan.name} camera path")
    obj.animation_data_create().action = action
    frames = np.arange(1, len(poses) + 1, dtype=np.float64)
    for path, values in (("location", locations), ("rotation_quaternion", rotations)):
        for index in range(values.shape[1]):
            fcurve = _new_fcurve(action, obj, path, index)
            fcurve.keyframe_points.add(len(frames))
            fcurve.keyframe_points.foreach_set("co", np.c_[frames, values[:, index]].astype(np.float32).ravel())
            fcurve.update()  # handles
    obj.location, obj.rotation_quaternion = locations[0], rotations[0]
    scene.frame_start, scene.frame_end = 1, len(camera_objects)
    return obj
