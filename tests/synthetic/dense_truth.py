"""Ground truth for the dense-surface stage: a rendered dive survey with known geometry.

A seabed (a large subdivided plane with gentle undulation) carries a hull-like
ellipsoid, a box and two cones that stand 30-45 % of the cameras' depth off it,
all covered with a rich multi-octave noise texture (no flat area, so stereo can
match everywhere). Blender renders it with Workbench (TEXTURE colour, FLAT light:
deterministic, noise-free, fast) from 24 known cameras: a lawnmower of three
strips plus a ring of obliques. The compositor writes Blender's own Z pass next
to every render: that is the independent depth reference (planar depth, the
camera-space z that COLMAP's depth maps hold too).

``make_scene(root)`` writes a standard COLMAP workspace::

    root/workspace/images/view_XX.png          the renders
    root/workspace/database.db                 real SIFT features + matches
    root/workspace/sparse/0                    the TRUE cameras (PINHOLE) and the
                                               points triangulated from the matches
    root/workspace/dense/{images,sparse,stereo}  pycolmap.undistort_images

and returns a :class:`Truth` (cameras, true depth maps, the true mesh, dense
area-uniform samples of the true surface with how many cameras see each).

``surface_scores`` scores a predicted surface Tanks-and-Temples style (precision,
completeness, F at a tolerance in ground pixels); ``depth_errors`` scores a depth
map; ``read_colmap_array`` reads COLMAP's ``.bin`` depth/normal maps.

Conventions: a Blender camera looks down its -Z with +Y up; a COLMAP camera looks
down +Z with +Y down (x_cam = R @ X + t). Both put pixel (0, 0)'s corner at the
image's top-left corner (COLMAP: the first pixel's centre is (0.5, 0.5)).
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap: uw_addon/deps.py, the import-order crash)
import numpy as np
from scipy.spatial import cKDTree

WIDTH, HEIGHT = 640, 480
LENS_MM, SENSOR_MM = 28.0, 36.0          # horizontal sensor fit: fx = LENS/SENSOR * WIDTH
TEXTURE_SIZE = 2048
NO_DEPTH = 1e5                           # Z pass beyond this: no geometry (background)


# ----------------------------------------------------------------------------- data

@dataclasses.dataclass
class TruthCamera:
    """A pinhole camera in COLMAP's convention (x_cam = R @ X + t, +z forward, +y down)."""
    name: str
    K: np.ndarray        # (3,3)
    R: np.ndarray        # (3,3) cam_from_world rotation
    t: np.ndarray        # (3,)
    width: int
    height: int
    blender_matrix: np.ndarray  # (4,4) Blender's matrix_world of the camera

    @property
    def center(self) -> np.ndarray:
        return -self.R.T @ self.t

    def project(self, points):
        """(u, v, z) of world points: pixel coordinates (corner convention) and camera depth."""
        cam = np.asarray(points, np.float64) @ self.R.T + self.t
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.K[0, 0] * cam[:, 0] / z + self.K[0, 2]
            v = self.K[1, 1] * cam[:, 1] / z + self.K[1, 2]
        return u, v, z


@dataclasses.dataclass
class Truth:
    root: Path
    workspace: Path
    images_dir: Path
    dense_dir: Path
    cameras: list               # [TruthCamera], in image-name order
    depths: np.ndarray          # (V,H,W) float32 true planar depth; 0 where no geometry
    object_masks: np.ndarray    # (V,H,W) bool: pixels on the objects (off the seabed)
    covered: np.ndarray         # (V,H,W) bool: pixels whose surface point >= 2 cameras see
    vertices: np.ndarray        # (N,3) true mesh, world
    faces: np.ndarray           # (M,3)
    samples: np.ndarray         # (S,3) area-uniform samples of the true surface in view
    sample_normals: np.ndarray  # (S,3)
    seen_by: np.ndarray         # (S,) how many cameras see each sample
    spacing: float              # mean distance between neighbouring samples (world)
    ground_px: float            # median ground sampling distance over the views (world)
    seconds: dict               # generation time by phase
    sparse_points: int = 0
    pairs: int = 0              # image pairs matched

    @property
    def visible(self) -> np.ndarray:
        """Samples seen by at least two cameras: what completeness is measured on."""
        return self.seen_by >= 2

    def sample_tree(self, step=1) -> cKDTree:
        """A k-d tree of every ``step``-th of the :attr:`samples` (built once)."""
        trees = self.__dict__.setdefault("_trees", {})
        if step not in trees:
            trees[step] = cKDTree(self.samples[::step])
        return trees[step]

    def trim_cameras(self):
        """The cameras as :class:`uw_addon.geometry.camera.Camera` (the project's one camera type)."""
        from uw_addon.geometry.camera import Camera
        return [Camera(np.asarray(c.K, float), np.asarray(c.R, float), np.asarray(c.t, float), int(c.width),
                       int(c.height), c.name) for c in self.cameras]


# ----------------------------------------------------------------------------- geometry of the scene

def seabed_height(x, y):
    """Gentle undulation (about +-0.15 m, wavelengths of metres): relief without steep slopes."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    return (0.10 * np.sin(0.9 * x + 0.3) * np.cos(0.7 * y - 0.4)
            + 0.06 * np.sin(0.45 * x - 1.1 * y + 1.0) + 0.03 * np.cos(1.9 * x + 1.3 * y))


# (kind, location xy, height of the base above the seabed, scale, rotation about z in degrees)
OBJECTS = (
    ("hull", (0.3, 0.4), 0.30, (1.7, 0.65, 0.95), 15.0),   # ellipsoid: top 1.25 m off the seabed
    ("box", (-2.3, -1.4), -0.05, (0.6, 0.4, 0.75), 25.0),  # 1.2 x 0.8 x 1.5 m
    ("cone", (2.4, -1.3), -0.05, (0.6, 0.6, 0.85), 0.0),   # 1.7 m tall
    ("cone", (-2.0, 1.7), -0.05, (0.45, 0.45, 0.6), 0.0),  # 1.2 m tall
)


def survey_poses():
    """Camera (centre, target, up hint) triples: a lawnmower of 3 strips x 6 stations at
    4.2 m over the seabed (outer strips tilted 15 degrees inwards, the centre strip
    alternately 10 degrees fore and aft), then a ring of 6 obliques (35 degrees).
    Along-track overlap is about 75 %, across-track about 60 %."""
    poses = []
    altitude = 4.2
    for row, y in enumerate((-1.6, 0.0, 1.6)):
        xs = np.linspace(-3.0, 3.0, 6)
        if row == 1:
            xs = xs[::-1]  # a lawnmower: the middle strip runs back
        for k, x in enumerate(xs):
            centre = np.array([x, y, altitude])
            if row == 1:
                lean = math.tan(math.radians(10.0)) * altitude * (1 if k % 2 else -1)
                target = np.array([x + lean, y, 0.0])
            else:
                target = np.array([x, y - np.sign(y) * math.tan(math.radians(15.0)) * altitude, 0.0])
            poses.append((centre, target, np.array([0.0, 1.0, 0.0])))
    for k in range(6):
        angle = 2 * math.pi * k / 6 + 0.3
        centre = np.array([3.6 * math.cos(angle), 3.0 * math.sin(angle), 4.0])
        direction = -centre / np.linalg.norm(centre[:2]) * np.array([1, 1, 0])
        target = centre + direction * math.tan(math.radians(35.0)) * 4.0
        target[2] = 0.0
        poses.append((centre, target, np.array([0.0, 0.0, 1.0])))
    return poses


def look_at(centre, target, up_hint) -> np.ndarray:
    """Blender matrix_world of a camera at ``centre`` looking at ``target`` (-Z forward, +Y up)."""
    forward = target - centre
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, up_hint)
    if np.linalg.norm(right) < 1e-6:
        right = np.cross(forward, [1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    matrix = np.eye(4)
    matrix[:3, 0], matrix[:3, 1], matrix[:3, 2], matrix[:3, 3] = right, up, -forward, centre
    return matrix


def blender_to_colmap(matrix_world, lens_mm, sensor_mm, width, height):
    """K, R, t in COLMAP's convention for a Blender camera (horizontal sensor fit, no shift,
    square pixels). Blender's camera axes (right, up, back) become COLMAP's (right, down,
    forward): flip the camera's Y and Z."""
    matrix_world = np.asarray(matrix_world, np.float64)
    rotation_c2w = matrix_world[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    R = rotation_c2w.T
    t = -R @ matrix_world[:3, 3]
    f = lens_mm / sensor_mm * width
    K = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
    return K, R, t


def noise_texture(size, seed) -> np.ndarray:
    """(size,size,3) float32 in [0,1]: octaves of smooth random noise from 6 to 384 texels,
    each colour channel independent, contrast stretched. Every region has detail at
    every scale, which is what a stereo matcher needs."""
    rng = np.random.default_rng(seed)
    image = np.zeros((size, size, 3), np.float32)
    for cell, weight in ((6, 1.0), (12, 0.9), (24, 0.8), (48, 0.7), (96, 0.6), (192, 0.5), (384, 0.4)):
        coarse = rng.random((size // cell + 2, size // cell + 2, 3)).astype(np.float32)
        big = cv2.resize(coarse, ((size // cell + 2) * cell, (size // cell + 2) * cell),
                         interpolation=cv2.INTER_CUBIC)[:size, :size]
        image += weight * (big - 0.5)
    image -= image.mean(axis=(0, 1))
    image /= 3.0 * image.std()
    return np.clip(image + 0.5, 0.0, 1.0)


# ----------------------------------------------------------------------------- Blender

def _image(bpy, name, pixels):
    image = bpy.data.images.new(name, pixels.shape[1], pixels.shape[0], alpha=False)
    rgba = np.ones(pixels.shape[:2] + (4,), np.float32)
    rgba[..., :3] = pixels[::-1]  # Blender's rows go bottom-up
    image.pixels.foreach_set(rgba.ravel())
    image.pack()
    return image


def _material(bpy, name, image):
    """A material whose active node is an image texture: Workbench's TEXTURE colour shows it."""
    material = bpy.data.materials.new(name)
    if material.node_tree is None:  # Blender 4.x; from 5.0 on materials always have nodes
        material.use_nodes = True
    nodes = material.node_tree.nodes
    texture = nodes.new("ShaderNodeTexImage")
    texture.image = image
    texture.interpolation = "Linear"
    bsdf = nodes.get("Principled BSDF")
    if bsdf is not None:
        material.node_tree.links.new(texture.outputs["Color"], bsdf.inputs["Base Color"])
    nodes.active = texture
    return material


def _scale_uvs(mesh, scale, offset):
    uv = np.empty(len(mesh.loops) * 2, np.float32)
    layer = mesh.uv_layers.active.data
    layer.foreach_get("uv", uv)
    uv = uv.reshape(-1, 2) * scale + offset
    layer.foreach_set("uv", uv.ravel())


def _seabed(bpy, size=20.0, cells=160, repeats=3):
    """The seabed grid with ``seabed_height`` relief and UVs ``repeats`` texture repeats across
    (3: 3 mm texels, the finest noise octave about 2 pixels wide in the views)."""
    n = cells + 1
    xs = np.linspace(-size / 2, size / 2, n)
    gx, gy = np.meshgrid(xs, xs, indexing="xy")
    vertices = np.stack([gx.ravel(), gy.ravel(), seabed_height(gx, gy).ravel()], axis=1)
    i, j = np.meshgrid(np.arange(cells), np.arange(cells), indexing="xy")
    corner = (j * n + i).ravel()
    quads = np.stack([corner, corner + 1, corner + n + 1, corner + n], axis=1)
    mesh = bpy.data.meshes.new("seabed")
    mesh.vertices.add(len(vertices))
    mesh.vertices.foreach_set("co", vertices.astype(np.float32).ravel())
    mesh.loops.add(quads.size)
    mesh.loops.foreach_set("vertex_index", quads.astype(np.int32).ravel())
    mesh.polygons.add(len(quads))
    mesh.polygons.foreach_set("loop_start", np.arange(0, quads.size, 4, dtype=np.int32))
    mesh.update(calc_edges=True)
    uv = mesh.uv_layers.new(name="UVMap")
    loop_xy = vertices[quads.ravel(), :2]
    uv.data.foreach_set("uv", ((loop_xy / size + 0.5) * repeats).astype(np.float32).ravel())
    mesh.validate()
    obj = bpy.data.objects.new("seabed", mesh)
    bpy.context.scene.collection.objects.link(obj)
    return obj


def _add_object(bpy, kind, xy, base, scale, rotation_deg):
    import mathutils
    ops = bpy.ops.mesh
    z0 = float(seabed_height(*xy)) + base
    if kind == "hull":
        ops.primitive_uv_sphere_add(segments=96, ring_count=48, radius=1.0)
        location = (xy[0], xy[1], z0)
    elif kind == "box":
        ops.primitive_cube_add(size=2.0)
        location = (xy[0], xy[1], z0 + scale[2])
    else:
        ops.primitive_cone_add(vertices=96, radius1=1.0, depth=2.0)
        location = (xy[0], xy[1], z0 + scale[2])
    obj = bpy.context.active_object
    obj.name = kind
    obj.location = location
    obj.scale = scale
    obj.rotation_euler = mathutils.Euler((0.0, 0.0, math.radians(rotation_deg)))
    bpy.ops.object.transform_apply(location=False, rotation=True, scale=True)
    return obj


def world_triangles(obj):
    """(vertices, triangles) of an object's mesh in world coordinates."""
    mesh = obj.data
    mesh.calc_loop_triangles()
    vertices = np.empty(len(mesh.vertices) * 3, np.float32)
    mesh.vertices.foreach_get("co", vertices)
    vertices = vertices.reshape(-1, 3).astype(np.float64)
    matrix = np.array(obj.matrix_world)
    vertices = vertices @ matrix[:3, :3].T + matrix[:3, 3]
    triangles = np.empty(len(mesh.loop_triangles) * 3, np.int32)
    mesh.loop_triangles.foreach_get("vertices", triangles)
    return vertices, triangles.reshape(-1, 3)


def build_blender_scene(bpy, seabed_repeats=3):
    """The textured scene in a fresh, empty Blender file; returns its mesh objects."""
    bpy.ops.wm.read_homefile(use_empty=True)
    scene = bpy.context.scene
    seabed_image = _image(bpy, "seabed texture", noise_texture(TEXTURE_SIZE, 1))
    object_image = _image(bpy, "object texture", noise_texture(TEXTURE_SIZE, 2))
    seabed = _seabed(bpy, repeats=seabed_repeats)
    seabed.data.materials.append(_material(bpy, "seabed", seabed_image))
    objects = [seabed]
    object_material = _material(bpy, "objects", object_image)
    # UV repeats per object so that the texels stay about a few millimetres wide.
    uv_scale = {"hull": (2.0, 1.0), "box": (1.0, 1.0), "cone": (1.5, 0.75)}
    for k, (kind, xy, base, scale, rotation) in enumerate(OBJECTS):
        obj = _add_object(bpy, kind, xy, base, scale, rotation)
        _scale_uvs(obj.data, np.array(uv_scale[kind]), np.array([0.13 * k, 0.29 * k]))
        obj.data.materials.append(object_material)
        objects.append(obj)
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.resolution_x, scene.render.resolution_y = WIDTH, HEIGHT
    scene.render.resolution_percentage = 100
    scene.render.pixel_aspect_x = scene.render.pixel_aspect_y = 1.0
    scene.render.image_settings.file_format = "PNG"
    scene.render.image_settings.color_mode = "RGB"
    scene.view_settings.view_transform = "Standard"
    scene.display.shading.light = "FLAT"
    scene.display.shading.color_type = "TEXTURE"
    scene.display.render_aa = "FXAA"  # 3x faster than 8 samples; textures are mipmapped
    scene.world = scene.world or bpy.data.worlds.new("world")
    return objects


def _depth_output(bpy, scene, directory):
    """Compositor: Blender's Z pass to a float EXR per render (Blender 5 node-group compositor)."""
    scene.view_layers[0].use_pass_z = True
    tree = bpy.data.node_groups.new("truth depth", "CompositorNodeTree")
    scene.compositing_node_group = tree
    layers = tree.nodes.new("CompositorNodeRLayers")
    output = tree.nodes.new("CompositorNodeOutputFile")
    output.directory = str(directory) + "/"
    output.format.media_type = "IMAGE"
    output.format.file_format = "OPEN_EXR"
    output.format.color_depth = "32"
    output.format.color_mode = "BW"
    output.file_output_items.new("FLOAT", "Z")
    tree.links.new(layers.outputs["Depth"], output.inputs[0])
    tree.interface.new_socket("Image", in_out="OUTPUT", socket_type="NodeSocketColor")
    group_output = tree.nodes.new("NodeGroupOutput")
    tree.links.new(layers.outputs["Image"], group_output.inputs[0])
    return output


def _read_float_image(bpy, path) -> np.ndarray:
    image = bpy.data.images.load(str(path))
    image.colorspace_settings.is_data = True
    width, height = image.size
    pixels = np.empty(width * height * image.channels, np.float32)
    image.pixels.foreach_get(pixels)
    bpy.data.images.remove(image)
    return pixels.reshape(height, width, -1)[::-1, :, 0].copy()


def render_views(bpy, images_dir, depth_dir, poses=None):
    """Render every pose (PNG) and its Z pass; return (cameras, depths). ``poses``: (centre,
    target, up hint) triples, :func:`survey_poses` by default."""
    from mathutils import Matrix
    scene = bpy.context.scene
    data = bpy.data.cameras.new("survey camera")
    data.lens, data.sensor_width, data.sensor_fit = LENS_MM, SENSOR_MM, "HORIZONTAL"
    data.shift_x = data.shift_y = 0.0
    data.clip_start, data.clip_end = 0.05, 100.0
    camera = bpy.data.objects.new("survey camera", data)
    scene.collection.objects.link(camera)
    scene.camera = camera
    output = _depth_output(bpy, scene, depth_dir)
    images_dir.mkdir(parents=True, exist_ok=True)
    cameras, depths = [], []
    for k, (centre, target, up) in enumerate(survey_poses() if poses is None else poses):
        name = f"view_{k:02d}"
        matrix = look_at(centre, target, up)
        camera.matrix_world = Matrix(matrix.tolist())
        output.file_name = name + "_"
        scene.render.filepath = str(images_dir / f"{name}.png")
        bpy.ops.render.render(write_still=True)
        depth = _read_float_image(bpy, depth_dir / f"{name}_Z.exr")
        depth[~(depth < NO_DEPTH)] = 0.0
        depths.append(depth)
        K, R, t = blender_to_colmap(np.array(camera.matrix_world), LENS_MM, SENSOR_MM, WIDTH, HEIGHT)
        cameras.append(TruthCamera(f"{name}.png", K, R, t, WIDTH, HEIGHT, np.array(camera.matrix_world)))
    return cameras, np.array(depths, np.float32)


# ----------------------------------------------------------------------------- COLMAP workspace

def write_colmap_workspace(workspace, cameras, pairs=None, max_num_features=4096):
    """database (real SIFT; matching of ``pairs`` of image names, all pairs if None),
    sparse/0 with the TRUE cameras and
    points triangulated from the matches at the known poses, and dense/ (undistorted)."""
    import pycolmap
    workspace = Path(workspace)
    database = workspace / "database.db"
    images_dir = workspace / "images"
    database.unlink(missing_ok=True)
    pycolmap.set_random_seed(0)  # RANSAC; the threads' order still varies the matches a little
    K = cameras[0].K
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = f"{K[0, 0]!r},{K[1, 1]!r},{K[0, 2]!r},{K[1, 2]!r}"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.sift.max_num_features = max_num_features
    extraction.sift.first_octave = 0  # no upsampling: 4x faster, the renders are sharp
    pycolmap.extract_features(database, images_dir, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=extraction,
                              device=pycolmap.Device.cpu)
    if pairs is None:
        pycolmap.match_exhaustive(database, device=pycolmap.Device.cpu)
    else:
        pair_list = workspace / "pairs.txt"
        pair_list.write_text("".join(f"{a} {b}\n" for a, b in pairs))
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(pair_list)
        pycolmap.match_image_pairs(database, pairing_options=pairing, device=pycolmap.Device.cpu)

    by_name = {c.name: c for c in cameras}
    db = pycolmap.Database.open(database)
    try:
        reconstruction = pycolmap.Reconstruction()
        for camera in db.read_all_cameras():
            reconstruction.add_camera(camera)
        for rig in db.read_all_rigs():
            reconstruction.add_rig(rig)
        db_images = db.read_all_images()
        pose_of_frame = {}
        for image in db_images:
            truth = by_name[image.name]
            pose_of_frame[image.frame_id] = pycolmap.Rigid3d(pycolmap.Rotation3d(truth.R), truth.t)
        for frame in db.read_all_frames():
            frame.rig_from_world = pose_of_frame[frame.frame_id]
            reconstruction.add_frame(frame)
        for image in db_images:
            reconstruction.add_image(image)
        for frame_id in pose_of_frame:
            reconstruction.register_frame(frame_id)
    finally:
        db.close()
    sparse = workspace / "sparse" / "0"
    sparse.mkdir(parents=True, exist_ok=True)
    reconstruction = pycolmap.triangulate_points(reconstruction, database, images_dir, sparse)
    reconstruction.write(sparse)
    dense = workspace / "dense"
    shutil.rmtree(dense, ignore_errors=True)
    pycolmap.undistort_images(dense, sparse, images_dir)
    return reconstruction


# ----------------------------------------------------------------------------- truth sampling

def sample_triangles(vertices, triangles, spacing, rng, max_samples=None):
    """Area-uniform random samples on triangles, about one per ``spacing**2`` of area.
    Returns (points, unit normals of their faces)."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    cross = np.cross(b - a, c - a)
    doubled = np.linalg.norm(cross, axis=1)
    keep = doubled > 0
    a, b, c, cross, doubled = a[keep], b[keep], c[keep], cross[keep], doubled[keep]
    count = int(math.ceil(doubled.sum() / 2 / spacing ** 2))
    if max_samples is not None:
        count = min(count, max_samples)
    # sorted: samples in the mesh's face order are near each other in memory, which makes
    # k-d tree queries several times faster than in random order
    face = np.sort(rng.choice(len(a), size=count, p=doubled / doubled.sum()))
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    points = (1 - s)[:, None] * a[face] + (s * (1 - r2))[:, None] * b[face] + (s * r2)[:, None] * c[face]
    return points, cross[face] / doubled[face][:, None]


def in_any_view(points, cameras, margin=0.0) -> np.ndarray:
    """Points in front of and projecting inside (image grown by ``margin`` of its size) some camera."""
    inside = np.zeros(len(points), bool)
    for camera in cameras:
        rest = np.flatnonzero(~inside)  # only the points no camera has taken yet
        u, v, z = camera.project(points[rest])
        mu, mv = margin * camera.width, margin * camera.height
        inside[rest] = (z > 0) & (u >= -mu) & (u < camera.width + mu) & (v >= -mv) & (v < camera.height + mv)
    return inside


def seen_matrix(points, cameras, depths, relative_tolerance=0.01) -> np.ndarray:
    """(S,V) bool: camera v sees point s, i.e. it projects inside the image and its depth
    matches the true depth at that pixel within ``relative_tolerance`` (not hidden)."""
    seen = np.zeros((len(points), len(cameras)), bool)
    for k, (camera, depth) in enumerate(zip(cameras, depths)):
        u, v, z = camera.project(points)
        inside = (z > 0) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
        index = np.flatnonzero(inside)
        true = depth[v[index].astype(np.int64), u[index].astype(np.int64)]
        seen[index[np.abs(z[index] - true) <= relative_tolerance * z[index]], k] = True
    return seen


def overlapping_pairs(seen, names, min_overlap=0.25):
    """Image pairs that share at least ``min_overlap`` of the smaller view's seen surface:
    the pairs worth matching (exhaustive matching of all pairs costs minutes on 2 cores)."""
    counts = seen[::20].astype(np.float32)
    shared = counts.T @ counts
    own = np.diag(shared)
    overlap = shared / np.maximum(np.minimum(own[:, None], own[None, :]), 1)
    i, j = np.nonzero(np.triu(overlap >= min_overlap, k=1))
    return [(names[a], names[b]) for a, b in zip(i, j)]


def ground_sampling_distance(cameras, depths) -> float:
    """The median over views of each view's median (depth / focal length in pixels)."""
    per_view = [np.median(d[d > 0]) / c.K[0, 0] for c, d in zip(cameras, depths)]
    return float(np.median(per_view))


def object_masks(cameras, depths, height_above=0.05) -> np.ndarray:
    """Pixels whose true 3D point stands more than ``height_above`` off the seabed."""
    masks = np.zeros(depths.shape, bool)
    v, u = np.mgrid[0:depths.shape[1], 0:depths.shape[2]]
    for k, (camera, depth) in enumerate(zip(cameras, depths)):
        points = backproject(camera, depth, u + 0.5, v + 0.5)
        masks[k] = (depth > 0) & (points[..., 2] > seabed_height(points[..., 0], points[..., 1]) + height_above)
    return masks


def covered_masks(cameras, depths, step=2) -> np.ndarray:
    """(V,H,W) bool: the pixel's true surface point is seen by at least two cameras (its
    own and another): only such pixels can be triangulated. Computed on every ``step``-th
    pixel and spread to its neighbours (nearest), which keeps it to seconds."""
    covered = np.zeros(depths.shape, bool)
    v, u = np.mgrid[0:depths.shape[1]:step, 0:depths.shape[2]:step]
    for k, (camera, depth) in enumerate(zip(cameras, depths)):
        coarse = depth[::step, ::step]
        points = backproject(camera, coarse, u + 0.5, v + 0.5).reshape(-1, 3)
        seen = seen_matrix(points, cameras, depths).sum(axis=1).reshape(coarse.shape) >= 2
        seen &= coarse > 0
        covered[k] = np.repeat(np.repeat(seen, step, axis=0), step, axis=1)[:depth.shape[0], :depth.shape[1]]
    return covered


def backproject(camera, depth, u, v) -> np.ndarray:
    """World points of pixel coordinates (u, v) at planar depth ``depth``."""
    x = (u - camera.K[0, 2]) / camera.K[0, 0] * depth
    y = (v - camera.K[1, 2]) / camera.K[1, 1] * depth
    cam = np.stack([x, y, depth], axis=-1)
    return (cam - camera.t) @ camera.R  # R.T @ (cam - t), row-wise


# ----------------------------------------------------------------------------- the scene

def make_scene(root, seed=0, seabed_repeats=3) -> Truth:
    """Build, render and reconstruct the synthetic survey under ``root`` (see module doc).

    ``seabed_repeats``: the seabed texture's repeats over its 20 m. With 3 the survey's 7 m sees
    one texture period, so photos of its two ends look alike: SfM from the renders alone then
    links them (24 of 24 registered at 0.63 px, yet no similarity maps its camera centres onto
    the true ones). An SfM test takes 1."""
    import bpy
    root = Path(root)
    workspace = root / "workspace"
    images_dir = workspace / "images"
    seconds = {}
    started = time.perf_counter()
    objects = build_blender_scene(bpy, seabed_repeats)
    cameras, depths = render_views(bpy, images_dir, root / "depth")
    seconds["render"] = time.perf_counter() - started

    vertices_all, faces_all, offset = [], [], 0
    for obj in objects:
        vertices, triangles = world_triangles(obj)
        vertices_all.append(vertices)
        faces_all.append(triangles + offset)
        offset += len(vertices)
    vertices, faces = np.concatenate(vertices_all), np.concatenate(faces_all)

    mark = time.perf_counter()
    ground_px = ground_sampling_distance(cameras, depths)
    spacing = ground_px  # samples one ground pixel apart: far finer than any tolerance used
    centroids = vertices[faces].mean(axis=1)
    in_view_faces = faces[in_any_view(centroids, cameras, margin=0.1)]
    samples, normals = sample_triangles(vertices, in_view_faces, spacing, np.random.default_rng(seed))
    inside = in_any_view(samples, cameras)
    samples, normals = samples[inside], normals[inside]
    seen = seen_matrix(samples, cameras, depths)
    masks = object_masks(cameras, depths)
    covered = covered_masks(cameras, depths)
    seconds["truth"] = time.perf_counter() - mark

    mark = time.perf_counter()
    pairs = overlapping_pairs(seen, [c.name for c in cameras])
    reconstruction = write_colmap_workspace(workspace, cameras, pairs)
    seconds["colmap"] = time.perf_counter() - mark
    seconds["total"] = time.perf_counter() - started
    return Truth(root, workspace, images_dir, workspace / "dense", cameras, depths, masks, covered,
                 vertices, faces, samples, normals, seen.sum(axis=1), spacing, ground_px, seconds,
                 sparse_points=reconstruction.num_points3D(), pairs=len(pairs))


# ----------------------------------------------------------------------------- scoring

def _surface_distance(queries, tree, reference_normals, spacing, bound=np.inf):
    """Distance from each query to a surface known by samples ``spacing`` apart: the
    distance to the nearest sample, less the in-plane part that the sampling leaves
    open (up to one spacing along the sample's tangent plane). Without normals, the
    plain nearest-sample distance. Queries with no sample within ``bound`` get inf:
    a bounded k-d search is many times faster where the other surface has holes."""
    distance, index = tree.query(queries, k=1, workers=-1, distance_upper_bound=bound)
    found = np.isfinite(distance)
    if reference_normals is None or not found.any():
        return distance
    offset = queries[found] - tree.data[index[found]]
    normal_part = np.abs(np.einsum("ij,ij->i", offset, reference_normals[index[found]]))
    tangential = np.sqrt(np.maximum(distance[found] ** 2 - normal_part ** 2, 0.0))
    distance[found] = np.sqrt(normal_part ** 2 + np.maximum(tangential - spacing, 0.0) ** 2)
    return distance


def surface_samples(vertices, faces, spacing, cameras=None, seed=1, max_samples=4_000_000):
    """(points, normals or None, spacing) standing for a predicted surface: area-uniform
    samples about ``spacing`` apart on its faces (only faces whose centroid is near some
    view when ``cameras`` are given: a far cocoon need not be sampled), or the vertices
    themselves for a point cloud (``faces`` None; then normals and spacing are None)."""
    vertices = np.asarray(vertices, np.float64).reshape(-1, 3)
    if faces is None or len(faces) == 0:
        return vertices, None, None
    faces = np.asarray(faces, np.int64)
    if faces.shape[1] == 4:  # quads: two triangles each
        faces = np.concatenate([faces[:, [0, 1, 2]], faces[:, [0, 2, 3]]])
    faces = faces[:, :3]
    if cameras is not None:
        faces = faces[in_any_view(vertices[faces].mean(axis=1), cameras, margin=0.1)]
        if len(faces) == 0:
            return np.zeros((0, 3)), np.zeros((0, 3)), spacing
    points, normals = sample_triangles(vertices, faces, spacing, np.random.default_rng(seed), max_samples)
    area = np.linalg.norm(np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                                   vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1).sum() / 2
    return points, normals, max(spacing, math.sqrt(area / max(len(points), 1)))


def surface_scores(pred_vertices, pred_faces_or_None, truth: Truth, tolerance_ground_px=4.0) -> dict:
    """Tanks-and-Temples style scores of a predicted surface against the true one.

    precision: share of predicted samples within the tolerance of the true surface, over
    the predicted samples that project into at least one view (a cocoon far outside every
    view is not counted; the cocoon inside the views is);
    completeness: share of the true samples seen by >= 2 cameras that have a predicted
    sample within the tolerance; f_score: their harmonic mean. The tolerance is
    ``tolerance_ground_px`` ground pixels (the survey's median ground sampling distance).
    Predicted faces are sampled as densely as the truth (one ground pixel apart, capped
    at 4M samples); a point cloud is scored by its points.
    """
    tolerance = tolerance_ground_px * truth.ground_px
    predicted, predicted_normals, predicted_spacing = surface_samples(
        pred_vertices, pred_faces_or_None, truth.spacing, truth.cameras)
    in_view = in_any_view(predicted, truth.cameras)
    predicted = predicted[in_view]
    if predicted_normals is not None:
        predicted_normals = predicted_normals[in_view]
    result = {"tolerance_world": float(tolerance), "ground_px": float(truth.ground_px),
              "predicted_samples": int(len(predicted)), "true_samples": int(truth.visible.sum())}
    if len(predicted) == 0:
        return {**result, "precision": 0.0, "completeness": 0.0, "f_score": 0.0,
                "median_error_ground_px": float("inf")}
    # Bounded searches: a sample at distance d from a surface sampled s apart costs a k-d
    # search over the (d/s)**2 samples nearer than that, minutes for a cocoon metres
    # away; beyond twice the tolerance is a miss all the same. The median error takes
    # those far samples' distances from a 64x sparser sampling (approximate by at most
    # 8 sample spacings, only where the error is over twice the tolerance anyway), on
    # 100k of the predicted samples.
    bound = 2 * tolerance + truth.spacing
    to_truth = _surface_distance(predicted, truth.sample_tree(), truth.sample_normals, truth.spacing, bound)
    some = np.random.default_rng(2).choice(len(predicted), size=min(len(predicted), 100_000), replace=False)
    errors = to_truth[some]
    far = ~np.isfinite(errors)
    if far.any():
        errors[far] = truth.sample_tree(step=64).query(predicted[some[far]], k=1, workers=-1)[0]
    median_error = np.median(errors)
    visible = truth.samples[truth.visible]
    to_prediction = _surface_distance(visible, cKDTree(predicted), predicted_normals, predicted_spacing,
                                      2 * tolerance + (predicted_spacing or 0.0))
    precision = float(np.mean(to_truth <= tolerance))
    completeness = float(np.mean(to_prediction <= tolerance))
    f_score = 2 * precision * completeness / (precision + completeness) if precision + completeness else 0.0
    return {**result, "precision": precision, "completeness": completeness, "f_score": float(f_score),
            "median_error_ground_px": float(median_error / truth.ground_px)}


def depth_errors(depth_map, true_depth, mask=None) -> dict:
    """Median relative depth error (|d - t| / t) over the mask's pixels that the map fills,
    and the fill fraction (share of the mask's pixels with a depth > 0). ``mask`` defaults
    to every pixel with a true depth."""
    depth_map = np.asarray(depth_map, np.float64)
    true_depth = np.asarray(true_depth, np.float64)
    mask = (true_depth > 0) if mask is None else (np.asarray(mask, bool) & (true_depth > 0))
    filled = mask & np.isfinite(depth_map) & (depth_map > 0)
    fill = float(filled.sum() / max(mask.sum(), 1))
    if not filled.any():
        return {"median_relative_error": float("inf"), "fill": fill, "pixels": int(mask.sum())}
    relative = np.abs(depth_map[filled] - true_depth[filled]) / true_depth[filled]
    return {"median_relative_error": float(np.median(relative)), "fill": fill, "pixels": int(mask.sum())}


def read_colmap_array(path) -> np.ndarray:
    """A COLMAP dense-stage array (``*.geometric.bin``, ``*.photometric.bin``, normal maps).

    COLMAP's ``Mat<T>::Write`` (src/colmap/mvs/mat.h) writes the text header
    ``width&height&channels&`` and then the float32 data, little-endian, channel by
    channel (planar), each channel row by row. Returns (H, W) or (H, W, C).
    """
    data = Path(path).read_bytes()
    fields, position = [], 0
    while len(fields) < 3:
        end = data.index(b"&", position)
        fields.append(int(data[position:end]))
        position = end + 1
    width, height, channels = fields
    values = np.frombuffer(data, "<f4", count=width * height * channels, offset=position)
    array = values.reshape(channels, height, width)
    return array[0].copy() if channels == 1 else np.moveaxis(array, 0, -1).copy()


def offset_along_normals(vertices, faces, distance) -> np.ndarray:
    """The mesh's vertices moved ``distance`` along their area-weighted vertex normals."""
    vertices = np.asarray(vertices, np.float64)
    cross = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], cross)
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return vertices + distance * normals


# ----------------------------------------------------------------------------- the project's meshes

def trimmed_mesh(vertices, faces, points, truth: Truth, density=None):
    """The mesh without its cocoon, trimmed as the pipeline trims before texturing
    (uw_addon.surface.run_surface: trim.classify against the points and cameras)."""
    from uw_addon.geometry.mesh import compact
    from uw_addon.trim import classify
    result = classify(vertices, faces, points, truth.trim_cameras(), density)
    return compact(vertices, faces[~result.cocoon])


def mesh_scores(mesh, points, truth: Truth, tolerance_ground_px=4.0) -> dict:
    """Scores of a Poisson mesh (a :class:`uw_addon.io.ply.PlyMesh`) raw (cocoon kept),
    trimmed, and of the points it was made from."""
    faces = mesh.faces[:, :3]
    raw = surface_scores(mesh.vertices, faces, truth, tolerance_ground_px)
    vertices, kept = trimmed_mesh(mesh.vertices, faces, points, truth, mesh.attributes.get("value"))
    trimmed = surface_scores(vertices, kept, truth, tolerance_ground_px)
    cloud = surface_scores(points, None, truth, tolerance_ground_px)
    return {"raw": raw, "trimmed": trimmed, "points": cloud}


def sparse_baseline(truth: Truth, output_dir, tolerance_ground_px=4.0) -> dict:
    """Today's surface of the scene: Poisson over the sparse model (uw_addon.surface.meshing, as
    the surface stage calls it), scored raw, trimmed, and as points."""
    from uw_addon.io.colmap import read_model
    from uw_addon.surface.meshing import MeshOptions, mesh_from_model
    from uw_addon.io.ply import read_ply
    model = read_model(truth.workspace / "sparse" / "0")
    path = mesh_from_model(model, Path(output_dir) / "sparse-poisson.ply", MeshOptions())
    return mesh_scores(read_ply(path), model.points.xyz, truth, tolerance_ground_px)


def dense_mesh_scores(truth: Truth, output_dir, tolerance_ground_px=4.0) -> dict:
    """The dense stage's ``dense/fused.ply`` (with normals) Poisson-meshed by
    uw_addon.surface.meshing.poisson_mesh, scored raw, trimmed, and as points."""
    from uw_addon.surface.meshing import MeshOptions, poisson_mesh
    from uw_addon.io.ply import read_ply
    fused = read_ply(truth.dense_dir / "fused.ply")
    if fused.normals is None:
        raise ValueError(f"{truth.dense_dir / 'fused.ply'} has no normals")
    path = poisson_mesh(fused.vertices, fused.normals, fused.colors, Path(output_dir) / "dense-poisson.ply",
                        MeshOptions())
    return mesh_scores(read_ply(path), fused.vertices, truth, tolerance_ground_px)


def _resized(array, shape):
    if array.shape == shape:
        return array
    return cv2.resize(array.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST)


def write_colmap_array(path, array) -> None:
    """Write ``array`` (H,W) or (H,W,C) in COLMAP's dense-stage layout (see read_colmap_array)."""
    array = np.asarray(array, "<f4")
    planes = array[None] if array.ndim == 2 else np.moveaxis(array, -1, 0)
    channels, height, width = planes.shape
    Path(path).write_bytes(f"{width}&{height}&{channels}&".encode() + np.ascontiguousarray(planes).tobytes())


def dense_depth_scores(truth: Truth, dense_dir=None) -> dict:
    """:func:`depth_errors` of the dense stage's ``dense/stereo/depth_maps/NAME.geometric.bin``
    against the Z pass, pooled over the views (the truth resampled, nearest, to the maps'
    size if they are smaller), on four sets of pixels: "objects" (off the seabed) and
    "objects_covered" (those whose surface point at least two cameras see: the ones
    stereo can triangulate), "all" and "all_covered"."""
    dense_dir = Path(dense_dir or truth.dense_dir)
    maps, trues, objects, covered = [], [], [], []
    for view, camera in enumerate(truth.cameras):
        depth = read_colmap_array(dense_dir / "stereo" / "depth_maps" / f"{camera.name}.geometric.bin")
        maps.append(depth.ravel())
        trues.append(_resized(truth.depths[view], depth.shape).ravel())
        objects.append(_resized(truth.object_masks[view].astype(np.float32), depth.shape).ravel() > 0.5)
        covered.append(_resized(truth.covered[view].astype(np.float32), depth.shape).ravel() > 0.5)
    maps, trues = np.concatenate(maps), np.concatenate(trues)
    objects, covered = np.concatenate(objects), np.concatenate(covered)
    return {"objects": depth_errors(maps, trues, objects),
            "objects_covered": depth_errors(maps, trues, objects & covered),
            "all": depth_errors(maps, trues), "all_covered": depth_errors(maps, trues, covered)}
