"""A viewpoint between two photos of a model, and a Blender camera there for Workbench renders
(the benches render meshes from where no photo was taken)."""

import numpy as np


def between_view(model):
    """(Blender matrix_world, lens in mm for a 36 mm sensor, width, height) of a viewpoint
    halfway between the two registered cameras nearest each other in the middle of the
    name order: centres averaged, rotations slerped. Rendering there shows the mesh as
    a photo would, but from a place no photo was taken."""
    from scipy.spatial.transform import Rotation, Slerp
    images = sorted(model.images.values(), key=lambda image: image.name)
    middle = len(images) // 2
    a, b = images[max(middle - 1, 0)], images[middle]
    centre = (a.center + b.center) / 2
    rotations = Rotation.from_matrix([a.rotation.T, b.rotation.T])  # camera to world
    c2w = Slerp([0.0, 1.0], rotations)(0.5).as_matrix()
    matrix = np.eye(4)
    matrix[:3, :3] = c2w @ np.diag([1.0, -1.0, -1.0])  # COLMAP (right, down, forward) to Blender's
    matrix[:3, 3] = centre
    camera = model.cameras[a.camera_id]
    fx = camera.focal[0]
    return matrix, fx / camera.width * 36.0, camera.width, camera.height, (a.name, b.name)


def view_camera(scene, view, extent: float, width: int):
    """The scene's camera at ``view`` (:func:`between_view`), clipping for a model of ``extent``,
    and a Workbench render ``width`` pixels wide in the photos' aspect."""
    import bpy
    from mathutils import Matrix
    matrix, lens, photo_width, photo_height, _ = view
    data = bpy.data.cameras.new("between")
    data.lens, data.sensor_width, data.sensor_fit = lens, 36.0, "HORIZONTAL"
    data.clip_start, data.clip_end = extent * 1e-3, extent * 10
    camera = bpy.data.objects.new("between", data)
    camera.matrix_world = Matrix(matrix.tolist())
    scene.collection.objects.link(camera)
    scene.camera = camera
    scene.render.engine = "BLENDER_WORKBENCH"
    scene.render.resolution_x = width
    scene.render.resolution_y = int(round(photo_height * width / photo_width))
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "PNG"
