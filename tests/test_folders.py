"""Output folders are made and tested before long work, and nothing is left on failure."""

import pytest

from gpis_addon.folders import FolderError, prepare_folder, remove_created
from gpis_addon.study import command_line as study_command_line


def test_prepare_folder_creates_the_missing_parents_and_remove_created_undoes_it(tmp_path):
    folder = tmp_path / "a" / "b" / "c"
    created = prepare_folder(str(folder))
    assert folder.is_dir() and list(folder.iterdir()) == []
    assert created == tuple(str(tmp_path / p) for p in ("a", "a/b", "a/b/c"))
    remove_created(created)
    assert not (tmp_path / "a").exists()


def test_a_file_in_the_way_is_named(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(FolderError, match="is not a folder"):
        prepare_folder(str(tmp_path / "file" / "out"))


def test_the_study_command_line_refuses_an_unwritable_out_before_the_study(tmp_path, capsys, monkeypatch):
    (tmp_path / "file").write_text("x")
    ran = []
    monkeypatch.setattr(study_command_line, "run_study", lambda *a, **k: ran.append(1))
    code = study_command_line.main(["--scene", "grazing", "--size", "4", "--out", str(tmp_path / "file" / "out")])
    assert code == 1 and not ran
    assert "error: --out:" in capsys.readouterr().err


def test_a_failed_study_leaves_no_folder_it_made(tmp_path, capsys, monkeypatch):
    def fail(*args, **kwargs):
        raise ValueError("no study")
    monkeypatch.setattr(study_command_line, "run_study", fail)
    out = tmp_path / "new" / "out"
    assert study_command_line.main(["--scene", "grazing", "--size", "4", "--out", str(out)]) == 2
    assert not (tmp_path / "new").exists()
