"""Issue 2: the operators' job runner: child processes report progress, errors and cancel."""

import pytest

from uw_addon.progress import Cancelled, Progress


def test_child_process_reports_a_failed_stage_as_an_error(extension):
    from uw_photogrammetry.operators.jobs import ChildProcessError_, child_process_work
    work = child_process_work(["import", "/nonexistent/model"])
    with pytest.raises(ChildProcessError_) as error:
        work(Progress())
    assert "/nonexistent/model" in str(error.value) or "not built yet" in str(error.value)

