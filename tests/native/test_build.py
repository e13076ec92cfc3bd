"""Building the C++ extension: a missing tool is named, not a traceback."""

import pytest

from triags.errors import BackendError
from triags.native import build as _ext


def test_missing_compiler_is_named(monkeypatch):
    monkeypatch.setattr(_ext, "_module", None)
    monkeypatch.setattr(_ext, "_error", None)
    monkeypatch.setattr(_ext.shutil, "which", lambda name: None)
    with pytest.raises(BackendError, match="C\\+\\+ compiler"):
        _ext.load()


def test_build_key_tracks_sources_and_cpu():
    key = _ext.build_key()
    assert len(key) == 16 and _ext.build_dir().name == key
