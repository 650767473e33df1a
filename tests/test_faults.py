"""Faults: runs killed with SIGKILL at chosen moments (each stage, inside artifact and mesh writes),
SIGINT, a second concurrent run, a damaged cache, a read-only work dir and a full disk.

Every kill is followed by a resume whose mesh must be byte-identical to an uninterrupted run with the
same seed. Kills use the cache's failpoints (``$RPG_FAILPOINT``, see `rpg_cli.cache.failpoint`), so a
kill lands where it is meant to, plus one kill at a random moment. CI runs a short selection; set
``RPG_FAULTS_LONG=1`` for every failpoint here, or run ``tools/fault_inject.py`` for the long mode
(20+ kills at random moments).
"""

from __future__ import annotations

import errno
import os
import random
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from rpg_cli.cache import FORMAT_VERSION, read_artifact, write_artifact
from rpg_cli.cli.app import app

from conftest import REAL

OBJ = REAL / "1b81d3db" / "render_cond"
LONG = bool(os.environ.get("RPG_FAULTS_LONG"))
STAGE_FILES = ("00_segment", "01_reconstruct", "02_select", "03_encode", "04_invert", "05_modulate", "06_denoise", "07_extract",
               "08_color")  # the eight stages, then the colouring step
runner = CliRunner()


def tiny_args(models, out: Path, wd: Path, seed: int = 0) -> list[str]:
    shape, recon = models
    return [
        "reconstruct", str(OBJ), "-o", str(out), "--work-dir", str(wd), "--views", "9,18", "--steps", "1",
        "--octree-resolution", "32", "--seed", str(seed), "--device", "cpu",
        "--weights", str(shape), "--recon-weights", str(recon), "-q",
    ]


def invoke(args: list[str]):
    return runner.invoke(app, args)


def one_line_error(res) -> str:
    """The single `error:` line of a failed run (asserting there is exactly one and no traceback)."""
    text = res.stderr if hasattr(res, "stderr") else res.output
    assert "Traceback" not in text, text
    lines = [ln for ln in text.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, text
    return lines[0]


def artifact(wd: Path, prefix: str) -> Path:
    (p,) = wd.glob(f"{prefix}.*.npz")
    return p


def assert_cache_sound(wd: Path) -> None:
    """Every artifact visible in the work dir is complete and says what its name says."""
    for p in wd.glob("*.npz"):
        art = read_artifact(p)  # raises on a half-written file
        assert art.header["format_version"] == FORMAT_VERSION
        assert p.name.split(".")[1] == art.header["key"][:12]
        assert p.name.split(".")[0][3:] == art.header["stage"]


def no_temporaries(*folders: Path) -> None:
    for f in folders:
        left = [p.name for p in f.glob(".*.tmp")]
        assert not left, f"temporary files left in {f}: {left}"


@pytest.fixture(scope="module")
def reference(random_models, tmp_path_factory):
    """An uninterrupted run: (mesh bytes, its work dir). Seed 0 gives a non-empty mesh with the random models."""
    root = tmp_path_factory.mktemp("ref")
    out, wd = root / "ref.ply", root / "ref.rpg"
    res = invoke(tiny_args(random_models, out, wd))
    assert res.exit_code == 0, res.output
    data = out.read_bytes()
    assert len(data) > 1000
    return data, wd


def seeded_workdir(reference, dst: Path, upto: int) -> Path:
    """A work dir holding the reference's artifacts of stages 0..upto-1 (a run that got that far)."""
    dst.mkdir(parents=True)
    for prefix in STAGE_FILES[:upto]:
        shutil.copy2(artifact(reference[1], prefix), dst)
    return dst


def spawn(models, out: Path, wd: Path, failpoint: str | None, seed: int = 0) -> subprocess.Popen:
    env = dict(os.environ)
    env.pop("RPG_FAILPOINT", None)
    if failpoint:
        env["RPG_FAILPOINT"] = failpoint
    return subprocess.Popen(
        [sys.executable, "-m", "rpg_cli", *tiny_args(models, out, wd, seed)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def resume_and_compare(models, reference, out: Path, wd: Path) -> None:
    res = invoke(tiny_args(models, out, wd))
    assert res.exit_code == 0, res.output
    assert out.read_bytes() == reference[0], "resumed mesh differs from the uninterrupted run"
    no_temporaries(wd, out.parent)
    assert_cache_sound(wd)


# -- SIGKILL at chosen moments -----------------------------------------------------------------------
# (failpoint, how many stages are already cached when the killed run starts)
KILLS_SHORT = [
    ("stage:reconstruct", 1),  # a model-heavy stage starts computing
    ("write:06_denoise.*", 6),  # half an artifact is in its temporary file
    ("write:out.ply", 8),  # half the output mesh is written (beside the user's files)
]
KILLS_LONG = KILLS_SHORT + [
    ("progress:denoise", 6),  # inside the denoising loop
    ("stage:segment", 0),
    ("write:00_segment.*", 0),
    ("rename:01_reconstruct.*", 1),
    ("saved:select", 2),
    ("stage:encode", 3),
    ("progress:invert", 4),
    ("write:04_invert.*", 4),
    ("stage:modulate", 5),
    ("rename:06_denoise.*", 6),
    ("stage:extract", 7),
    ("write:07_extract.*", 7),
    ("saved:extract", 7),
    ("rename:out.ply", 8),
]


@pytest.mark.parametrize("point,cached", KILLS_LONG if LONG else KILLS_SHORT, ids=lambda v: str(v))
def test_sigkill_then_resume_gives_identical_mesh(random_models, reference, tmp_path, point, cached):
    wd = seeded_workdir(reference, tmp_path / "w.rpg", cached)
    out = tmp_path / "out.ply"
    proc = spawn(random_models, out, wd, f"kill@{point}")
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == -signal.SIGKILL, f"the failpoint {point} was not reached:\n{err}"
    assert not out.exists() or out.read_bytes() == reference[0]
    assert_cache_sound(wd)  # the killed run left no half artifact under a real name
    if point.startswith("write:"):  # the half-written temporary file is there ...
        folder = out.parent if point == "write:out.ply" else wd
        assert list(folder.glob(".*.tmp"))
    resume_and_compare(random_models, reference, out, wd)  # ... and the resume clears it


def test_sigkill_at_a_random_moment(random_models, reference, tmp_path):
    """A kill with no failpoint: at a random time while the last stages compute."""
    rng = random.Random(int(os.environ.get("RPG_FAULTS_SEED", "0")))
    wd = seeded_workdir(reference, tmp_path / "w.rpg", 5)
    out = tmp_path / "out.ply"
    proc = spawn(random_models, out, wd, None)
    lock = wd / ".lock"
    t_end = time.monotonic() + 120
    while not _lock_held(lock) and proc.poll() is None and time.monotonic() < t_end:
        time.sleep(0.02)
    time.sleep(rng.uniform(0.0, 1.0))
    proc.kill()
    proc.communicate(timeout=60)
    assert_cache_sound(wd)
    resume_and_compare(random_models, reference, out, wd)


def _lock_held(lock: Path) -> bool:
    import fcntl

    if not lock.exists():
        return False
    fd = os.open(lock, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        return True
    finally:
        os.close(fd)
    return False


def _wait_stopped(proc: subprocess.Popen, timeout: float = 300) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise AssertionError(f"process ended before its failpoint: {proc.communicate()[1]}")
        state = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        if state == "T":
            return
        time.sleep(0.02)
    raise AssertionError("failpoint not reached in time")


# -- SIGINT and a concurrent second run ----------------------------------------------------------------
def _stop_point(point: str) -> str:
    return f"stop@{point}"


STOP_SIGNALS = {"SIGINT": (signal.SIGINT, 130, "interrupted"), "SIGTERM": (signal.SIGTERM, 143, "terminated")}


@pytest.mark.parametrize("sig", sorted(STOP_SIGNALS))
@pytest.mark.parametrize("point", ["progress:denoise", "write:06_denoise.*"] if LONG else ["progress:denoise"])
def test_stop_signal_is_clean_and_a_concurrent_run_refuses(random_models, reference, tmp_path, point, sig):
    """The run stops itself (SIGSTOP) at `point`, holding the lock: a second run on the same work dir
    refuses (exit 2, one line); then SIGINT (exit 130) or SIGTERM (a scheduler's stop, exit 143): one
    clean line, no partial file anywhere, the lock released, and the rerun resumes."""
    signum, code, word = STOP_SIGNALS[sig]
    wd = seeded_workdir(reference, tmp_path / "w.rpg", 6)
    out = tmp_path / "out.ply"
    before = sorted(p.name for p in wd.iterdir())
    proc = spawn(random_models, out, wd, _stop_point(point))
    try:
        _wait_stopped(proc)
        assert _lock_held(wd / ".lock")
        second = invoke(tiny_args(random_models, tmp_path / "second.ply", wd))
        assert second.exit_code == 2
        assert "another rpg run" in one_line_error(second)
        assert not (tmp_path / "second.ply").exists()
        proc.send_signal(signum)
        proc.send_signal(signal.SIGCONT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, err
    assert "Traceback" not in err and word in err
    assert len([ln for ln in err.splitlines() if ln.strip()]) == 1, err
    assert not out.exists() and not _lock_held(wd / ".lock")
    no_temporaries(wd, tmp_path)
    after = sorted(p.name for p in wd.iterdir() if p.name != ".lock")
    assert after == [n for n in before if n != ".lock"], "the interrupted run left files behind"
    resume_and_compare(random_models, reference, out, wd)


def test_sigint_at_a_random_moment_is_130_or_complete(random_models, reference, tmp_path):
    """A real SIGINT from outside while torch computes: either a clean stop (130, one line, nothing
    partial) or, when it lands after the work is done, a normal exit with the right mesh; never death
    by signal (CPython does that to a plain KeyboardInterrupt seen inside pybind11 calls)."""
    rng = random.Random(int(os.environ.get("RPG_FAULTS_SEED", "0")) + 1)
    wd = seeded_workdir(reference, tmp_path / "w.rpg", 4)
    out = tmp_path / "out.ply"
    proc = spawn(random_models, out, wd, None)
    t_end = time.monotonic() + 120
    while not _lock_held(wd / ".lock") and proc.poll() is None and time.monotonic() < t_end:
        time.sleep(0.02)
    time.sleep(rng.uniform(0.0, 0.8))
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode in (0, 130), (proc.returncode, err)
    assert "Traceback" not in err
    if proc.returncode == 130:
        assert [ln for ln in err.splitlines() if ln.strip()] == [ln for ln in err.splitlines() if "interrupted" in ln]
        assert not out.exists()
        no_temporaries(wd, tmp_path)
    resume_and_compare(random_models, reference, out, wd)


# -- a damaged cache -----------------------------------------------------------------------------------
def _damage(path: Path, how: str, wd: Path) -> None:
    if how == "truncated":
        path.write_bytes(path.read_bytes()[: path.stat().st_size * 2 // 3])
    elif how == "bitflip":  # one bit inside the array data: the zip CRC must catch it
        data = bytearray(path.read_bytes())
        with zipfile.ZipFile(path) as zf:
            info = max((i for i in zf.infolist() if not i.filename.startswith("__header__")), key=lambda i: i.file_size)
        off = info.header_offset
        start = off + 30 + int.from_bytes(data[off + 26 : off + 28], "little") + int.from_bytes(data[off + 28 : off + 30], "little")
        assert info.file_size > 200
        data[start + info.file_size - 8] ^= 0x10  # in the last array element
        path.write_bytes(bytes(data))
    elif how == "version":
        a = read_artifact(path)
        write_artifact(path, a.arrays, dict(a.header, format_version=FORMAT_VERSION + 1))
    elif how == "other_stage":  # the modulate artifact copied under the denoise name
        shutil.copyfile(artifact(wd, "05_modulate"), path)
    elif how == "other_key":  # a denoise artifact of another configuration under this name
        a = read_artifact(path)
        write_artifact(path, a.arrays, dict(a.header, key="0" * 64))
    elif how == "no_header":
        a = read_artifact(path)
        np.savez(path.with_suffix(""), **a.arrays)  # np.savez appends .npz
    elif how == "directory":
        path.unlink()
        (path / "sub").mkdir(parents=True)
    elif how == "garbage":
        path.write_bytes(os.urandom(3000))
    elif how == "empty":
        path.write_bytes(b"")
    else:  # pragma: no cover
        raise ValueError(how)


@pytest.mark.parametrize(
    "how", ["truncated", "bitflip", "version", "other_stage", "other_key", "no_header", "directory", "garbage", "empty"]
)
def test_damaged_artifact_is_reported_and_recomputed(random_models, reference, tmp_path, how):
    wd = seeded_workdir(reference, tmp_path / "w.rpg", 8)
    target = artifact(wd, "06_denoise")
    _damage(target, how, wd)
    out = tmp_path / "out.ply"
    res = invoke(tiny_args(random_models, out, wd))
    assert res.exit_code == 0, res.output
    warnings = [ln for ln in res.output.splitlines() if ln.startswith("warning:")]
    assert len(warnings) == 1 and target.name in warnings[0] and "recomputing denoise" in warnings[0], res.output
    assert out.read_bytes() == reference[0]
    assert_cache_sound(wd)
    # the recomputed artifact holds the reference's arrays exactly (its header differs: timings)
    new, ref = read_artifact(target), read_artifact(artifact(reference[1], "06_denoise"))
    assert sorted(new.arrays) == sorted(ref.arrays)
    for name in ref.arrays:
        np.testing.assert_array_equal(new[name], ref[name])


def test_stale_temporaries_and_a_broken_chain_record_are_harmless(random_models, reference, tmp_path):
    wd = seeded_workdir(reference, tmp_path / "w.rpg", 8)
    (wd / ".06_denoise.abc.12345.tmp").write_bytes(b"half")
    (wd / "last_chain.json").write_text("{not json")
    out = tmp_path / "out.ply"
    (tmp_path / ".out.ply.999999999.x.tmp").write_bytes(b"half a mesh of a dead run")
    live = tmp_path / f".out.ply.{os.getpid()}.y.tmp"  # a live writer's file is left alone
    live.write_bytes(b"")
    res = invoke(tiny_args(random_models, out, wd))
    assert res.exit_code == 0, res.output
    assert out.read_bytes() == reference[0]
    assert not list(wd.glob(".*.tmp")) and not (tmp_path / ".out.ply.999999999.x.tmp").exists()
    assert live.exists()
    st = invoke(["status", str(wd), "--json"])
    assert st.exit_code == 0, st.output


# -- read-only work dir, full disk ---------------------------------------------------------------------
@pytest.fixture
def readonly_dir(tmp_path):
    """A folder nobody can write to: chmod when not root; as root a read-only tmpfs (else skip)."""
    d = tmp_path / "ro"
    d.mkdir()
    if os.geteuid() != 0:
        d.chmod(0o555)
        yield d
        d.chmod(0o755)
        return
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(d)], capture_output=True)
    if r.returncode != 0:
        pytest.skip("running as root and cannot mount a read-only tmpfs")
    try:
        yield d
    finally:
        subprocess.run(["umount", str(d)], check=False)


def test_readonly_work_dir_refuses(random_models, tmp_path, readonly_dir):
    out = tmp_path / "out.ply"
    res = invoke(tiny_args(random_models, out, readonly_dir / "w.rpg"))
    assert res.exit_code == 2, res.output
    assert "w.rpg" in one_line_error(res)
    assert not out.exists()
    # an existing but read-only work dir is refused as well
    res = invoke(tiny_args(random_models, out, readonly_dir))
    assert res.exit_code == 2, res.output
    assert str(readonly_dir) in one_line_error(res)
    # and a read-only output folder
    res = invoke(tiny_args(random_models, readonly_dir / "out.ply", tmp_path / "w2.rpg"))
    assert res.exit_code == 2 and "not writable" in one_line_error(res)


@pytest.mark.parametrize(
    "cached,victim,named",
    [(6, ".06_denoise.", "06_denoise"), (9, ".last_chain.json.", "last_chain.json"), (9, ".out.ply.", "out.ply")],
    ids=["artifact", "record", "mesh"],
)
def test_full_disk_is_one_line_and_loses_nothing(random_models, reference, tmp_path, monkeypatch, cached, victim, named):
    """fsync of a temporary file fails with ENOSPC (a full disk): exit 2, one line naming the file, no
    temporary left, the artifacts already written survive; with space again the rerun finishes, identical."""
    wd = seeded_workdir(reference, tmp_path / "w.rpg", cached)
    out = tmp_path / "out.ply"
    real_fsync = os.fsync

    def full(fd):
        name = os.path.basename(os.path.realpath(f"/proc/self/fd/{fd}"))
        if name.startswith(victim) and name.endswith(".tmp"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", full)
    res = invoke(tiny_args(random_models, out, wd))
    assert res.exit_code == 2, res.output
    line = one_line_error(res)
    assert "No space left on device" in line and named in line, line
    assert not out.exists()
    no_temporaries(wd, tmp_path)
    assert len(list(wd.glob("*.npz"))) == cached
    monkeypatch.setattr(os, "fsync", real_fsync)
    resume_and_compare(random_models, reference, out, wd)


def test_a_signal_that_c_code_turned_into_another_error_is_still_a_clean_stop():
    # a SIGINT's exception raised while torch's C code calls back into Python can come out as another error
    # ("ValueError: could not determine the shape of object type 'torch.storage.UntypedStorage'", seen once in
    # the random-moment test on a loaded machine): the run was stopped by the signal all the same, so it exits
    # 130 with the clean-stop line, not 1 with "internal error"; the same error without a signal stays internal
    import typer

    from rpg_cli.cli.common import EXIT_INTERNAL, EXIT_INTERRUPTED, run_guarded

    def interrupted_inside_c():
        try:
            os.kill(os.getpid(), signal.SIGINT)  # rpg's handler raises RunInterrupted here
            time.sleep(5)
        except KeyboardInterrupt:
            raise ValueError("could not determine the shape of object type 'torch.storage.UntypedStorage'") from None
        raise AssertionError("the signal never arrived")

    def broken():
        raise ValueError("could not determine the shape of object type 'torch.storage.UntypedStorage'")

    for body, code in ((interrupted_inside_c, EXIT_INTERRUPTED), (broken, EXIT_INTERNAL), (interrupted_inside_c, EXIT_INTERRUPTED)):
        with pytest.raises(typer.Exit) as e:
            run_guarded(body)
        assert e.value.exit_code == code, body.__name__
