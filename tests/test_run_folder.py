"""The run folder rules: never lose earlier results, refuse folders that are not runs."""

import os

import pytest

from dynslam.errors import OutputError
from dynslam.io.files import write_text
from dynslam.io.run_folder import is_run_folder, prepare_run_folder, read_marker, write_marker


def test_new_folder_is_created(tmp_path):
    out = tmp_path / "a" / "b"
    prepare_run_folder(str(out))
    assert out.is_dir()


def test_foreign_folder_is_refused_and_overwrite_keeps_foreign_files(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="not a dynslam run"):
        prepare_run_folder(str(tmp_path))
    (tmp_path / "trajectory.txt").write_text("old")
    prepare_run_folder(str(tmp_path), overwrite=True)
    assert (tmp_path / "notes.txt").read_text() == "mine"
    assert not (tmp_path / "trajectory.txt").exists()


def test_earlier_run_needs_resume_or_overwrite(tmp_path):
    write_marker(str(tmp_path), "interrupted", frames=3)
    assert is_run_folder(str(tmp_path))
    assert read_marker(str(tmp_path))["frames"] == 3
    with pytest.raises(OutputError, match="--resume"):
        prepare_run_folder(str(tmp_path))
    prepare_run_folder(str(tmp_path), resume=True)  # allowed: continues it
    prepare_run_folder(str(tmp_path), overwrite=True)
    assert not is_run_folder(str(tmp_path))


def test_complete_run_has_nothing_to_resume(tmp_path):
    write_marker(str(tmp_path), "complete", frames=3)
    with pytest.raises(OutputError) as err:
        prepare_run_folder(str(tmp_path), resume=True)
    text = str(err.value)
    assert "\n" not in text and str(tmp_path) in text and "complete, nothing to resume" in text
    assert "--overwrite" in text
    assert is_run_folder(str(tmp_path))  # refused before anything was touched


def test_input_sequence_folder_is_never_the_output(tmp_path):
    seq = tmp_path / "seq"
    (seq / "masks").mkdir(parents=True)
    (seq / "masks" / "0001.png").write_bytes(b"truth")
    (seq / "rgb.txt").write_text("1.0 rgb/0001.png\n")
    for kwargs in ({}, {"overwrite": True}):
        with pytest.raises(OutputError) as err:
            prepare_run_folder(str(seq), input_folder=str(seq), **kwargs)
        assert "\n" not in str(err.value) and str(seq) in str(err.value) and "input sequence folder" in str(err.value)
    with pytest.raises(OutputError, match="input sequence folder"):  # the same folder by another path
        prepare_run_folder(str(seq / ".." / "seq"), input_folder=str(seq), overwrite=True)
    assert (seq / "masks" / "0001.png").read_bytes() == b"truth"
    prepare_run_folder(str(seq / "run"), input_folder=str(seq))  # a subfolder is fine
    assert (seq / "run").is_dir()


def test_resume_needs_a_run(tmp_path):
    with pytest.raises(OutputError, match="nothing to resume"):
        prepare_run_folder(str(tmp_path / "missing"), resume=True)
    (tmp_path / "x").write_text("")
    with pytest.raises(OutputError, match="nothing to resume"):
        prepare_run_folder(str(tmp_path), resume=True)


def test_unwritable_folder(tmp_path, monkeypatch):
    # As root, permissions do not stop writes: simulate the OS refusing instead.
    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(os, "makedirs", refuse)
    with pytest.raises(OutputError, match="not writable"):
        prepare_run_folder(str(tmp_path / "run"))


def test_atomic_write_leaves_old_file_on_failure(tmp_path):
    from dynslam.io.files import atomic_open

    target = tmp_path / "f.txt"
    write_text(str(target), "old")
    with pytest.raises(RuntimeError):
        with atomic_open(str(target)) as fh:
            fh.write("half")
            raise RuntimeError("killed")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["f.txt"]


def test_report_lists_only_the_keys_a_user_changed():
    """report.md's "config changed from the defaults": a default run's resolved config
    (keyframes.reuse=auto decided) lists nothing; loops off lists loops.enabled only (reuse
    follows it); an explicit reuse that differs from what auto gives is listed."""
    from dynslam.config import load_config, resolve_config
    from dynslam.report import _changed_keys

    assert _changed_keys(resolve_config(load_config(None, []))) == []
    assert _changed_keys(resolve_config(load_config(None, ["loops.enabled=false"]))) == ["`loops.enabled` = `False`"]
    assert _changed_keys(resolve_config(load_config(None, ["loops.enabled=false", "keyframes.reuse=true"]))) == [
        "`keyframes.reuse` = `True`", "`loops.enabled` = `False`"]


def test_overwrite_removes_every_output_a_run_writes(tmp_path):
    """A file of the earlier run left beside the new run's would pass for the new run's."""
    from dynslam.io.run_folder import RUN_OUTPUTS

    write_marker(str(tmp_path), "complete", frames=3)
    for name in ("trajectory.txt", "trajectory_raw.txt", "keyframes.txt", "metrics.json", "report.md"):
        assert name in RUN_OUTPUTS
        (tmp_path / name).write_text("old run")
    (tmp_path / "notes.txt").write_text("mine")
    prepare_run_folder(str(tmp_path), overwrite=True)
    assert sorted(os.listdir(tmp_path)) == ["notes.txt"]


def test_atomic_write_under_a_file_names_that_file(tmp_path):
    from dynslam.io.files import write_text

    (tmp_path / "cmp").write_text("a file where a folder is expected")
    for target in (tmp_path / "cmp" / "table.md", tmp_path / "cmp" / "sub" / "table.md"):
        with pytest.raises(OutputError) as err:
            write_text(str(target), "x")
        text = str(err.value)
        assert "\n" not in text and text.startswith(f"{tmp_path / 'cmp'}: exists and is not a folder")
        assert str(target) in text


@pytest.mark.skipif(os.name != "posix", reason="flock")
@pytest.mark.parametrize("how", ["new", "overwrite", "resume"])
def test_a_folder_another_run_is_writing_into_is_refused(tmp_path, how):
    import fcntl

    from dynslam.io.run_folder import release_run_folder

    out = tmp_path / "run"
    out.mkdir()
    if how != "new":
        write_marker(str(out), "interrupted" if how == "resume" else "complete", frames=4)
        write_text(str(out / "trajectory.txt"), "the other run's trajectory\n")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    other = os.open(out, os.O_RDONLY)  # another run holds the folder's lock (as prepare_run_folder takes it)
    try:
        fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(OutputError) as err:
            prepare_run_folder(str(out), overwrite=how == "overwrite", resume=how == "resume")
        assert str(err.value) == (f"{out}: another dynslam run is writing into this folder now (expected a folder no "
                                  "other run uses: wait for that run to end, or choose another --out)")
        assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # nothing read, removed or written
    finally:
        os.close(other)
    prepare_run_folder(str(out), overwrite=how == "overwrite", resume=how == "resume")  # the other run ended
    try:  # ... and this one holds the lock now
        again = os.open(out, os.O_RDONLY)
        with pytest.raises(BlockingIOError):
            fcntl.flock(again, fcntl.LOCK_EX | fcntl.LOCK_NB)
        os.close(again)
    finally:
        release_run_folder(str(out))
