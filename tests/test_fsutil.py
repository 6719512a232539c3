"""fsutil: atomic directory and file writes (no half-written target, old target kept, no temp left)."""

import os

import pytest

from eventgem_jax.fsutil import atomic_dir, atomic_write_file


class Boom(Exception):
    pass


def _tree(root):
    out = {}
    for base, _, files in os.walk(root):
        for f in files:
            p = os.path.join(base, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, root)] = fh.read()
    return out


def test_atomic_dir_new_target(tmp_path):
    target = tmp_path / "sub" / "out"  # parent created
    with atomic_dir(target) as d:
        assert os.path.isdir(d) and not target.exists()  # nothing visible while writing
        with open(os.path.join(d, "a.txt"), "w") as f:
            f.write("new")
    assert _tree(target) == {"a.txt": b"new"}
    assert sorted(os.listdir(tmp_path / "sub")) == ["out"]  # no temporary folder left


def test_atomic_dir_replaces_old_target(tmp_path):
    target = tmp_path / "out"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with atomic_dir(target) as d:
        with open(os.path.join(d, "a.txt"), "w") as f:
            f.write("new")
    assert _tree(target) == {"a.txt": b"new"}  # replaced, not merged
    assert os.listdir(tmp_path) == ["out"]


@pytest.mark.parametrize("existed", [False, True])
def test_atomic_dir_writer_raises(tmp_path, existed):
    target = tmp_path / "out"
    if existed:
        target.mkdir()
        (target / "old.txt").write_text("old")
    with pytest.raises(Boom):
        with atomic_dir(target) as d:
            with open(os.path.join(d, "a.txt"), "w") as f:
                f.write("half")
            raise Boom
    if existed:
        assert _tree(target) == {"old.txt": b"old"}  # old target intact
    else:
        assert not target.exists()  # no half-written target
    assert os.listdir(tmp_path) == (["out"] if existed else [])  # temporary folder removed


def test_atomic_dir_rename_fails_keeps_old(tmp_path, monkeypatch):
    target = tmp_path / "out"
    target.mkdir()
    (target / "old.txt").write_text("old")
    real = os.rename

    def rename(src, dst):
        if os.fspath(dst) == os.fspath(target) and os.path.basename(os.fspath(src)) == "new":
            raise OSError("rename failed")
        return real(src, dst)

    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(OSError, match="rename failed"):
        with atomic_dir(target) as d:
            with open(os.path.join(d, "a.txt"), "w") as f:
                f.write("new")
    assert _tree(target) == {"old.txt": b"old"}
    assert os.listdir(tmp_path) == ["out"]


def test_atomic_dir_uncreated_for_orbax_style_writers(tmp_path):
    target = tmp_path / "out"
    with atomic_dir(target, create=False) as d:
        assert not os.path.exists(d) and os.path.isdir(os.path.dirname(d))
        os.mkdir(d)
        with open(os.path.join(d, "a.txt"), "w") as f:
            f.write("x")
    assert _tree(target) == {"a.txt": b"x"}
    assert os.listdir(tmp_path) == ["out"]


def test_atomic_write_file(tmp_path):
    path = tmp_path / "f.npz"
    seen = []

    def write(tmp):
        seen.append(tmp)
        assert tmp.endswith(".npz") and os.path.dirname(tmp) == str(tmp_path)
        with open(tmp, "w") as f:
            f.write("new")

    atomic_write_file(path, write, suffix=".npz")
    assert path.read_text() == "new" and os.listdir(tmp_path) == ["f.npz"]
    assert os.path.basename(seen[0]) == f".f.npz.{os.getpid()}.tmp.npz"


@pytest.mark.parametrize("existed", [False, True])
def test_atomic_write_file_writer_raises(tmp_path, existed):
    path = tmp_path / "f.json"
    if existed:
        path.write_text("old")

    def write(tmp):
        with open(tmp, "w") as f:
            f.write("ha")
        raise Boom

    with pytest.raises(Boom):
        atomic_write_file(path, write)
    if existed:
        assert path.read_text() == "old"
    else:
        assert not path.exists()
    assert os.listdir(tmp_path) == (["f.json"] if existed else [])
