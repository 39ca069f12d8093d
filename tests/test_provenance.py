"""The checkout's code hash (provenance.py): what it covers and what it does not."""

import shutil

import pytest

from rover_testbed import provenance


def _tree(root):
    (root / "rover_testbed" / "slam" / "__pycache__").mkdir(parents=True)
    (root / "rover_testbed" / "slam" / "ekf.py").write_text("A = 1\n")
    (root / "rover_testbed" / "slam" / "__pycache__" / "ekf.cpython-311.pyc").write_bytes(b"\0compiled")
    (root / "rover_testbed" / "slam" / "__pycache__" / "stray.py").write_text("B = 1\n")  # a .py, but a cache's
    (root / "rover_testbed" / "viz").mkdir()
    (root / "rover_testbed" / "viz" / "figures.py").write_text("TITLE = 'a'\n")  # draws results, makes none
    (root / "rover_testbed" / "notes.txt").write_text("not code")
    (root / "models").mkdir()
    (root / "models" / "rover.xml").write_text("<mujoco/>")
    (root / "models" / ".rover.xml.swp").write_text("an editor's")
    (root / "terrains").mkdir()
    (root / "terrains" / "paper.toml").write_text("generator = 'fbm'\n")
    (root / "scenarios").mkdir()
    (root / "scenarios" / "paper.toml").write_text("name = 'paper'\n")
    return root


@pytest.fixture
def digest_of(monkeypatch):
    def digest(root):
        monkeypatch.setattr(provenance, "REPO_ROOT", root)
        return provenance.read_code_digest()  # uncached: the process's own is cached
    return digest


def test_the_hash_covers_the_modules_models_and_terrain_presets_only(tmp_path, digest_of, monkeypatch):
    root = _tree(tmp_path / "a")
    monkeypatch.setattr(provenance, "REPO_ROOT", root)
    assert [p.as_posix() for p in provenance.code_files()] == [
        "models/rover.xml", "rover_testbed/slam/ekf.py", "terrains/paper.toml"]
    before = digest_of(root)
    (root / "rover_testbed" / "notes.txt").write_text("edited")
    (root / "scenarios" / "paper.toml").write_text("name = 'edited'\n")  # a plan holds its scenario, resolved
    (root / "rover_testbed" / "slam" / "__pycache__" / "stray.py").write_text("B = 2\n")
    (root / "rover_testbed" / "viz" / "figures.py").write_text("TITLE = 'b'\n")
    (root / "models" / ".rover.xml.swp").write_text("edited")
    assert digest_of(root) == before
    (root / "models" / "rover.xml").write_bytes(b"<mujoco/>".replace(b">", b">\r\n"))  # autocrlf's line ends
    crlf = digest_of(root)
    (root / "models" / "rover.xml").write_bytes(b"<mujoco/>\n")
    assert crlf == digest_of(root)
    (root / "models" / "rover.xml").write_text("<mujoco/>")
    for path, text in (("terrains/paper.toml", "generator = 'ridged'\n"), ("models/rover.xml", "<mujoco model='x'/>"),
                       ("rover_testbed/slam/ekf.py", "A = 2\n")):
        (root / path).write_text(text)
        assert digest_of(root) != before, path
        before = digest_of(root)


def test_the_hash_is_the_same_wherever_the_checkout_is_and_sees_renames(tmp_path, digest_of):
    a = _tree(tmp_path / "a")
    b = shutil.copytree(a, tmp_path / "elsewhere" / "b")
    assert digest_of(a) == digest_of(b)
    (b / "terrains" / "paper.toml").rename(b / "terrains" / "rough.toml")  # same bytes, another preset
    assert digest_of(a) != digest_of(b)


def test_the_commit_is_none_outside_a_git_checkout(tmp_path, monkeypatch):
    monkeypatch.setattr(provenance, "REPO_ROOT", _tree(tmp_path / "a"))
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))  # not the checkout of a folder above
    assert provenance.git_commit() is None


def test_the_process_reads_its_hash_once(tmp_path, monkeypatch):
    """What a process runs is what it imported first: the cached hash stays, the fresh one
    follows an edit."""
    root = _tree(tmp_path / "a")
    monkeypatch.setattr(provenance, "REPO_ROOT", root)
    provenance.code_digest.cache_clear()
    try:
        first = provenance.code_digest()
        (root / "terrains" / "paper.toml").write_text("generator = 'ridged'\n")
        assert provenance.code_digest() == first != provenance.read_code_digest()
    finally:
        provenance.code_digest.cache_clear()  # the real checkout's, next time


def test_this_checkouts_files():
    names = {p.as_posix() for p in provenance.code_files()}
    assert {"rover_testbed/provenance.py", "models/rover.xml", "terrains/rough.toml"} <= names
    assert not any("__pycache__" in n or n.startswith("rover_testbed/viz/") for n in names)


def test_the_commit_says_when_the_code_differs_from_it(tmp_path, monkeypatch):
    import subprocess

    root = _tree(tmp_path / "repo")
    git = ["git", "-C", str(root), "-c", "user.name=t", "-c", "user.email=t@t"]
    try:
        subprocess.run(git + ["init", "-q"], check=True)
        subprocess.run(git + ["add", "."], check=True)
        subprocess.run(git + ["commit", "-qm", "x"], check=True)
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("no git here")
    monkeypatch.setattr(provenance, "REPO_ROOT", root)
    commit = provenance.git_commit()
    assert commit is not None and len(commit) == 12 and "+" not in commit
    (root / "scenarios" / "paper.toml").write_text("name = 'other'\n")  # not code: no +edits
    assert provenance.git_commit() == commit
    (root / "terrains" / "paper.toml").write_text("generator = 'ridged'\n")
    assert provenance.git_commit() == commit + "+edits"
