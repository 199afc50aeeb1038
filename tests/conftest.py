"""Shared fixtures. bpy is imported only by tests that ask for it (the ``bpy`` fixture).

Importing bpy adds every installed extension's wheels to ``sys.path``, so
``BLENDER_USER_EXTENSIONS`` points at an empty temp dir before the first
import: the tests see this checkout, never a user's installed add-ons.
"""
import os
import sys
import tempfile

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

os.environ.setdefault("BLENDER_USER_EXTENSIONS", tempfile.mkdtemp(prefix="btf-test-ext-"))


def pytest_configure(config):
    config.addinivalue_line("markers", "bpy: needs bpy (Blender as a Python module)")


def pytest_collection_modifyitems(config, items):
    """A test that asks for the ``bpy`` fixture is a Blender-side test (``-m bpy``, ``make test BPY=…``)
    even where its module forgot the marker."""
    for item in items:
        if "bpy" in getattr(item, "fixturenames", ()) and item.get_closest_marker("bpy") is None:
            item.add_marker(pytest.mark.bpy)


@pytest.fixture
def bpy():
    """bpy with factory settings and an empty scene, fresh for each test."""
    import bpy as _bpy
    _bpy.ops.wm.read_factory_settings(use_empty=True)
    yield _bpy
    _bpy.ops.wm.read_factory_settings(use_empty=True)


@pytest.fixture
def ext():
    """The repository root loaded as the extension package ``btf_material`` (no bpy import by itself)."""
    from btf_addon.extension import load_extension
    return load_extension()


@pytest.fixture(scope="session")
def extension_zip(tmp_path_factory):
    """``(zip path, wheel paths)``: the extension zip, built once per test process as `make extension` builds
    it (wheels cached in ./wheels)."""
    from installed import build_extension_zip
    return build_extension_zip(tmp_path_factory.mktemp("build"))
