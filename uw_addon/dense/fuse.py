"""Fusion of the depth maps into one point cloud, by COLMAP (``pycolmap.stereo_fusion``).

pycolmap 4.2.1: ``output_type="PLY"`` writes a binary PLY at ``output_path`` plus the
visibility file ``output_path + ".vis"`` (``"bin"`` would write a sparse-model folder
instead). We point it at temporary names and move both into place on success, so a
failed or cancelled fusion leaves the previous ``fused.ply`` as it was. Fusion reads
``stereo/fusion.cfg`` and ``stereo/{depth,normal}_maps/<name>.<input_type>.bin``,
and uses the sparse model's shared points to decide which photos overlap, so a
workspace without 3D points fuses almost nothing.
"""

from __future__ import annotations

import contextlib
import os
import threading
from pathlib import Path

from ..deps import pycolmap as _pycolmap
from ..io.files import atomic_path
from ..progress import Cancelled


def fuse(dense_dir, output=None, input_type: str = "geometric", options=None, progress=None) -> int:
    """Fuse ``dense_dir``'s maps into ``output`` (default ``dense_dir/fused.ply``), replacing
    it and its ``.vis`` only on success;
    return the number of points. ``options``: a ``pycolmap.StereoFusionOptions``.
    ``progress.cancelled`` is watched while COLMAP runs and cancels it (pycolmap then
    raises InterruptedError, turned into :class:`Cancelled`)."""
    pycolmap = _pycolmap()
    dense_dir = Path(dense_dir)
    output = Path(output) if output is not None else dense_dir / "fused.ply"
    options = options if options is not None else pycolmap.StereoFusionOptions()
    token = pycolmap.CancellationToken()
    done = threading.Event()

    def watch():
        while not done.wait(0.2):
            if progress is not None and progress.cancelled:
                token.cancel()
                return

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    with atomic_path(output, suffix=".ply") as tmp:
        vis_tmp = Path(str(tmp) + ".vis")
        try:
            rec = pycolmap.stereo_fusion(output_path=str(tmp), workspace_path=str(dense_dir),
                                         workspace_format="COLMAP", pmvs_option_name="option-all",
                                         input_type=input_type, options=options, output_type="PLY",
                                         cancellation_token=token)
            done.set()
            if progress is not None and progress.cancelled:
                raise Cancelled("cancelled by the user")
            count = rec.num_points3D()
        except InterruptedError:  # what pycolmap raises once the token is cancelled
            _remove_leftovers(tmp)
            raise Cancelled("cancelled by the user") from None
        except BaseException:
            _remove_leftovers(tmp)
            raise
        finally:
            done.set()
    if vis_tmp.exists():
        os.replace(vis_tmp, str(output) + ".vis")
    return count


def _remove_leftovers(tmp: Path) -> None:
    """Files COLMAP made beside the temporary PLY: its .vis, and the
    ``<stem>.partial.ply`` (+ ``.vis``) it writes first and leaves when cancelled.
    The temporary name is unique (mkstemp), so everything starting with it is ours."""
    for path in tmp.parent.glob(tmp.stem + "*"):
        if path != tmp:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(path)
