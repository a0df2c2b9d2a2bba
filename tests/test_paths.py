"""flightgnn.paths: inputs and outputs checked before the work, atomic writes that leave nothing behind."""

from __future__ import annotations

import json

import pytest

from flightgnn.metrics import write_json
from flightgnn.paths import PathError, atomic_path, check_input_path, check_output_path, write_atomic
from flightgnn.render import save_figure
from flightgnn.scene import generate_scene


def blocked_outputs(tmp_path):
    """(path, problem) pairs: under a file, a folder where a file goes, a missing folder."""
    (tmp_path / "file").write_text("x")
    (tmp_path / "folder").mkdir()
    return [(tmp_path / "file" / "m.json", "is a file, not a folder"),
            (tmp_path / "folder", "is a folder; give a file name"),
            (tmp_path / "missing" / "m.json", "does not exist")]


def test_a_blocked_output_path_is_refused_naming_the_path_and_creating_nothing(tmp_path):
    for path, problem in blocked_outputs(tmp_path):
        with pytest.raises(PathError, match=problem) as e:
            check_output_path(path, what="--json", make_parents=False)
        assert str(e.value).startswith(f"--json {path}: ") and "\n" not in str(e.value)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "folder"]
    assert list((tmp_path / "folder").iterdir()) == []


def test_missing_folders_are_allowed_only_with_make_parents_and_still_not_created(tmp_path):
    deep = tmp_path / "a" / "b" / "m.json"
    assert check_output_path(deep, what="--out", make_parents=True) == deep
    assert check_output_path(tmp_path / "run", what="--out", make_parents=True, directory=True) == tmp_path / "run"
    assert list(tmp_path.iterdir()) == []  # checked, not created: a failed start leaves no empty folders
    (tmp_path / "run").write_text("x")
    with pytest.raises(PathError, match="is a file, not a folder"):
        check_output_path(tmp_path / "run", what="--out", make_parents=True, directory=True)
    with pytest.raises(PathError, match="is a file, not a folder"):
        check_output_path(tmp_path / "run" / "sub" / "m.json", what="--out", make_parents=True)


def test_inputs_missing_empty_or_not_a_checkpoint_are_named(tmp_path):
    (tmp_path / "empty.pt").write_bytes(b"")
    (tmp_path / "text.pt").write_text("not a checkpoint\n")
    for name, problem in [("missing.pt", "not found"), ("empty.pt", "is empty"), ("text.pt", "truncated or corrupt"),
                          (".", "is a folder, not a file")]:
        with pytest.raises(PathError, match=problem):
            check_input_path(tmp_path / name, what="--checkpoint")
    (tmp_path / "scene.xml").write_text("<mujoco/>")
    assert check_input_path(tmp_path / "scene.xml", what="--check") == tmp_path / "scene.xml"


def test_a_failed_write_leaves_the_old_file_and_no_temp_file(tmp_path):
    path = tmp_path / "m.json"
    path.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(path) as tmp:
        tmp.write_text("half")
        raise RuntimeError("the writer failed")
    assert path.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["m.json"]
    write_atomic(path, "new")
    assert path.read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["m.json"]


def test_the_library_writers_leave_no_temp_file_when_the_target_is_a_folder(tmp_path):
    """The rename onto a folder fails after the temp file was written: the temp file must go too."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from flightgnn.checkpoint import atomic_torch_save

    scene = generate_scene("easy", seed=0)
    writers = {"m.json": lambda p: write_json(p, {"a": 1}), "scene.xml": scene.save,
               "fig.png": lambda p: save_figure(plt.figure(), p), "ck.pt": lambda p: atomic_torch_save({"a": 1}, p)}
    for name, write in writers.items():
        (tmp_path / name).mkdir()
        with pytest.raises(OSError):
            write(tmp_path / name)
        assert list((tmp_path / name).iterdir()) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(writers)
    write_json(tmp_path / "ok.json", {"x": 0.5})
    assert json.loads((tmp_path / "ok.json").read_text()) == {"x": 0.5}
