"""What every command shares: error → exit-code mapping, JSON output, not-yet-implemented."""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import traceback
from typing import Any, Callable, NoReturn

import typer

from rpg_cli.console import CONSOLE
from rpg_cli.errors import InputError

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_INPUT = 2
EXIT_INTERRUPTED = 130
EXIT_TERMINATED = 143  # 128 + SIGTERM, as a shell reports a process ended by it


def _one_line(msg: str) -> str:
    return " ".join(str(msg).split())


def fail(message: str, code: int = EXIT_INPUT) -> NoReturn:
    """Print one line on stderr and exit with `code`."""
    CONSOLE.print(f"[bold red]error:[/] {_one_line(message)}", soft_wrap=True, markup=True)
    raise typer.Exit(code)


class RunInterrupted(KeyboardInterrupt):
    """SIGINT while a command runs. A subclass on purpose: CPython flags a plain KeyboardInterrupt that
    passes through a nested C-level Python call (pybind11 in torch) as unhandled and then ends the
    process by SIGINT (exit -2, no message) even after `run_guarded` handled it."""


class RunTerminated(RunInterrupted):
    """SIGTERM while a command runs (a job scheduler's stop): the same clean stop as SIGINT, exit 143."""


_PHASE: dict[str, Any] = {"now": "starting", "stop": None}
"""`now`: the command's phase; `stop`: the stop a signal raised during it (RunInterrupted or RunTerminated)."""


def on_sigint(signum: int, frame: Any) -> None:
    """rpg's SIGINT handler: interrupt a running command; once its work is done, let it exit normally."""
    if _PHASE["now"] == "done":
        return
    _PHASE["stop"] = RunInterrupted
    raise RunInterrupted()


def on_sigterm(signum: int, frame: Any) -> None:
    """rpg's SIGTERM handler: stop like SIGINT (temporaries cleaned, lock released), exit 143."""
    if _PHASE["now"] == "done":
        return
    _PHASE["stop"] = RunTerminated
    raise RunTerminated()


def install_sigint_handler() -> None:
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, on_sigint)
        signal.signal(signal.SIGTERM, on_sigterm)


def run_guarded(fn: Callable[[], Any], verbose: bool = False) -> Any:
    """Run a command body, mapping errors to rpg's exit codes (0 ok, 2 bad input, 1 internal,
    130 SIGINT, 143 SIGTERM)."""
    prev = prev_term = None
    if threading.current_thread() is threading.main_thread():
        prev = signal.getsignal(signal.SIGINT)
        prev_term = signal.getsignal(signal.SIGTERM)
        signal.signal(signal.SIGINT, on_sigint)
        signal.signal(signal.SIGTERM, on_sigterm)
    _PHASE["now"], _PHASE["stop"] = "running", None
    try:
        return _guarded(fn, verbose)
    finally:
        _PHASE["now"] = "done"
        if prev is not None and prev is not on_sigint:  # in-process callers (tests) get theirs back
            signal.signal(signal.SIGINT, prev)
        if prev_term is not None and prev_term is not on_sigterm:
            signal.signal(signal.SIGTERM, prev_term)


def _guarded(fn: Callable[[], Any], verbose: bool) -> Any:
    try:
        return fn()
    except typer.Exit:
        raise
    except InputError as e:
        fail(str(e), EXIT_INPUT)
    except KeyboardInterrupt as e:
        _stopped(RunTerminated if isinstance(e, RunTerminated) else RunInterrupted)
    except MemoryError:
        fail("out of memory; try a lower --octree-resolution or fewer views", EXIT_INTERNAL)
    except Exception as e:  # noqa: BLE001 - the last line of defence: never a bare traceback
        if _PHASE["stop"] is not None:
            # the signal's exception, raised inside C code that calls back into Python, can come out as another
            # (torch's tensor constructors turn it into "ValueError: could not determine the shape of object
            # type ..."): the run was still stopped by the signal, and cleaned up on the way out the same
            _stopped(_PHASE["stop"])
        if verbose or os.environ.get("RPG_TRACEBACK"):
            traceback.print_exc(file=sys.stderr)
        fail(f"internal error: {type(e).__name__}: {e} (rerun with -v for the traceback)", EXIT_INTERNAL)


def _stopped(stop: type) -> NoReturn:
    """The clean stop after SIGINT (exit 130) or SIGTERM (`RunTerminated`, 143): one line, the work dir kept."""
    what = "terminated" if stop is RunTerminated else "interrupted"
    CONSOLE.print(f"[bold yellow]{what}:[/] stopped cleanly; rerun the same command to resume", soft_wrap=True)
    raise typer.Exit(EXIT_TERMINATED if stop is RunTerminated else EXIT_INTERRUPTED)


def emit_json(obj: dict[str, Any]) -> None:
    """Print exactly one JSON object on stdout."""
    sys.stdout.write(json.dumps(obj, sort_keys=True, default=_json_default) + "\n")
    sys.stdout.flush()


def _json_default(o: Any) -> Any:
    try:
        import numpy as np

        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
    except ImportError:  # pragma: no cover
        pass
    if hasattr(o, "__fspath__"):
        return os.fspath(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def not_implemented(command: str) -> NoReturn:
    fail(f"`rpg {command}` is not implemented yet in this version", EXIT_INPUT)
