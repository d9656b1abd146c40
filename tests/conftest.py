"""Shared fixtures. Tests run against the real bpy module and the real pycolmap."""

from pathlib import Path

import pytest

# cv2 before anything can load pycolmap (uw_addon/deps.py: the import-order crash).
import cv2  # noqa: F401

from tests.helpers import DATASETS, ROOT, load_extension
# The trim surveys, here so that each is built once a session, whichever folder uses it.
from tests.synthetic.trim_scene import noisy_survey, sheets_survey, survey  # noqa: F401 (fixtures)

# Fixtures that take over about 10 s to build here (pytest --durations, the setup of the first
# test to use one): a test that uses one is slow, or the quick tier would pay for the fixture.
SLOW_FIXTURES = {"dense_scene", "sparse_scores", "sheets_survey", "cli_workspace", "cli_run",
                 "texture_truth", "pipeline_run", "finished"}


@pytest.fixture(scope="session")
def extension():
    """The extension, registered in this process's bpy."""
    import bpy  # noqa: F401
    return load_extension()


@pytest.fixture
def empty_blend(extension):
    """A fresh, empty scene with the extension registered; returns ``bpy``."""
    import bpy
    bpy.ops.wm.read_homefile(use_empty=True)
    return bpy


@pytest.fixture(scope="session")
def datasets():
    """``../shared/datasets`` (for benchmarks and optional real-data tests)."""
    if not DATASETS.is_dir():
        pytest.skip("../shared/datasets is not present")
    return DATASETS


POOL_SAMPLE = ROOT / "samples" / "pool" / "images"


@pytest.fixture(scope="session")
def pool_small(tmp_path_factory):
    """The repository's pool sample (10 real underwater frames) downscaled to 400x225:
    real SfM on it takes seconds, and it ships with the repository (CI has it)."""
    folder = tmp_path_factory.mktemp("pool_small")
    for source in sorted(POOL_SAMPLE.glob("*.jpg")):
        image = cv2.imread(str(source))
        assert cv2.imwrite(str(folder / source.name), cv2.resize(image, (400, 225), interpolation=cv2.INTER_AREA))
    return folder


@pytest.fixture(scope="session")
def browser(tmp_path_factory):
    """Headless Chromium (Debian's, tools/setup installs it) driven by Selenium; skips when no
    Chromium or no chromedriver is on this machine. The flags keep it off the network and
    its first-run chores; the profile is a fresh folder."""
    import shutil
    chromium = next((path for path in (shutil.which("chromium"), shutil.which("chromium-browser"),
                                       "/usr/bin/chromium") if path and Path(path).is_file()), None)
    driver_path = shutil.which("chromedriver") or "/usr/bin/chromedriver"
    if chromium is None or not Path(driver_path).is_file():
        pytest.skip("no chromium and chromedriver here (tools/setup installs Debian's chromium and "
                    "chromium-driver where it runs as root with apt-get)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--window-size=1200,900", f"--user-data-dir={tmp_path_factory.mktemp('chromium')}"):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service(driver_path), options=options)
    try:
        yield driver
    finally:
        driver.quit()


def pytest_collection_modifyitems(config, items):
    """The tiers that follow from a test's fixtures: slow ones, real datasets, the package index."""
    for item in items:
        fixtures = getattr(item, "fixturenames", ())
        if SLOW_FIXTURES.intersection(fixtures):
            item.add_marker(pytest.mark.slow)
        if "datasets" in fixtures:
            item.add_marker(pytest.mark.datasets)
        if "linux_zip" in fixtures:
            item.add_marker(pytest.mark.network)
