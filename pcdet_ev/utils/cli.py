"""What every command-line tool shares: one way to fail, one rule for output folders.

Failing (`run_cli`): a user mistake (a `USER_ERRORS` exception: ValueError, which includes
ConfigError and the registry's UnknownModuleError, or OSError, which includes
FileNotFoundError / FileExistsError / PermissionError) prints one line `error: <message>` on
stderr and gives exit code 2; any other exception is a bug and keeps its traceback. `--debug`
anywhere before `--set` (or the environment variable PCDET_EV_DEBUG=1) also prints the
traceback of a user mistake. A tool's `__main__` block is `sys.exit(run_cli(main))`, with
`main(argv)` raising instead of printing.

Output folders (`check_output_dir` / `mark_output_dir`): a tool that writes a folder refuses an
existing non-empty folder unless it holds the tool's own marker file (it is the tool's earlier
output) or the override flag (`--overwrite`) is given; then files of the same name are replaced
and other files stay. Check first (no side effects), mark when about to write. Output files
(`check_output_file`): an existing file is replaced only when it begins as the tool's own output
does, or with the override flag.

Numeric flags that bound what a tool keeps or how often it saves (`int_at_least`) refuse values
that would keep or save nothing, at parsing.
"""

from __future__ import annotations

import argparse
import os
import sys
import traceback
from pathlib import Path
from typing import Any, Callable, List, Optional, Sequence, TextIO, Tuple, Type, Union

__all__ = [
    "DEBUG_ENV",
    "USER_ERRORS",
    "add_debug_argument",
    "add_overwrite_argument",
    "check_output_dir",
    "check_output_file",
    "error_line",
    "int_at_least",
    "mark_output_dir",
    "marker_path",
    "repo_path",
    "run_cli",
]

DEBUG_ENV = "PCDET_EV_DEBUG"
DEBUG_FLAG = "--debug"
USER_ERRORS: Tuple[Type[BaseException], ...] = (ValueError, OSError)

PathLike = Union[str, "os.PathLike[str]"]


def add_debug_argument(parser: argparse.ArgumentParser) -> None:
    """Adds `--debug` (for --help; run_cli reads and removes it before the tool parses argv)."""
    parser.add_argument(
        DEBUG_FLAG,
        action="store_true",
        help=f"print the Python traceback of an error (or set {DEBUG_ENV}=1)",
    )


def add_overwrite_argument(parser: argparse.ArgumentParser, what: str = "--out") -> None:
    """Adds `--overwrite`: write into an existing non-empty `what` that is not this tool's."""
    parser.add_argument(
        "--overwrite",
        action="store_true",
        help=f"write into an existing non-empty {what} folder (files of the same name replaced)",
    )


def _pop_debug(argv: List[str]) -> bool:
    """Removes `--debug` from argv before `--set` (whose values are taken verbatim)."""
    end = argv.index("--set") if "--set" in argv else len(argv)
    found = DEBUG_FLAG in argv[:end]
    if found:
        argv[:end] = [a for a in argv[:end] if a != DEBUG_FLAG]
    return found


def error_line(exc: BaseException) -> str:
    """The one-line message of `exc` (whitespace folded; for an error re-raised by a DataLoader
    worker, the original error's last line, not the worker's traceback text)."""
    text = str(exc)
    if "Original Traceback" in text:  # torch's ExceptionWrapper.reraise
        lines = [ln for ln in text.splitlines() if ln.strip()]
        last = lines[-1].strip() if lines else text
        name = type(exc).__name__ + ": "
        text = last[len(name) :] if last.startswith(name) else last
    text = " ".join(text.split())
    return text or type(exc).__name__


def run_cli(
    main_fn: Callable[[List[str]], Any],
    argv: Optional[Sequence[str]] = None,
    stderr: Optional[TextIO] = None,
) -> int:
    """Calls `main_fn(argv)` (default sys.argv[1:], `--debug` removed) and returns the exit code:
    main's int result, else 0; 2 after printing `error: ...` for a USER_ERRORS exception."""
    args = list(sys.argv[1:] if argv is None else argv)
    debug = _pop_debug(args) or os.environ.get(DEBUG_ENV, "") not in ("", "0")
    stream = stderr if stderr is not None else sys.stderr
    try:
        result = main_fn(args)
    except USER_ERRORS as exc:
        if debug:
            traceback.print_exc(file=stream)
        print(f"error: {error_line(exc)}", file=stream)
        return 2
    if isinstance(result, int) and not isinstance(result, bool):
        return result
    return 0


# --------------------------------------------------------------------------- output folders


def marker_path(path: PathLike, marker: str) -> Path:
    """The marker file that says `path` is output of the tool named `marker`."""
    return Path(path) / f".pcdet_ev-{marker}"


def check_output_dir(
    path: PathLike,
    overwrite: bool = False,
    marker: Optional[str] = None,
    flag: str = "--overwrite",
    what: str = "--out",
) -> Path:
    """Checks that the tool `marker` may write into folder `path`; changes nothing on disk.

    Allowed: `path` does not exist, is an empty folder, holds `marker_path(path, marker)` (the
    tool's own earlier output), or `overwrite` is True. Otherwise FileExistsError naming `what`,
    the folder and `flag`; a `path` that is a file is a FileExistsError whatever `overwrite`."""
    out = Path(path)
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{what} {out}: exists and is not a folder")
    if not out.is_dir() or overwrite:
        return out
    if marker is not None and marker_path(out, marker).is_file():
        return out
    if next(iter(out.iterdir()), None) is not None:
        whose = f" (no {marker_path(out, marker).name}: not written by {marker})" if marker else ""
        raise FileExistsError(
            f"{what} {out}: folder exists and is not empty{whose}; pass {flag} to write into it "
            f"(files of the same name are replaced) or choose another folder"
        )
    return out


def check_output_file(
    path: PathLike,
    own: Union[str, Callable[[str], bool]],
    overwrite: bool = False,
    tool: str = "this tool",
    flag: str = "--overwrite",
    what: str = "--out",
) -> Path:
    """Checks that a tool may write file `path`; changes nothing on disk. Allowed: it does not
    exist, it is the tool's own earlier output (`own`: its first line, or a test of the file's
    text), or `overwrite`. Otherwise FileExistsError naming `what`, the file and `flag`; a
    folder is refused always."""
    out = Path(path)
    if out.is_dir():
        raise FileExistsError(f"{what} {out}: is a folder, expected a file")
    if not out.exists() or overwrite:
        return out
    try:
        text = out.read_text(encoding="utf-8", errors="replace")
    except OSError as err:
        raise FileExistsError(f"{what} {out}: exists and cannot be read ({err})") from None
    if isinstance(own, str):
        mine, how = text.split("\n", 1)[0] == own, f" (its first line is not {own!r})"
    else:
        mine, how = bool(own(text)), ""
    if not mine:
        raise FileExistsError(
            f"{what} {out}: exists and was not written by {tool}{how}; pass {flag} to "
            "replace it or choose another file"
        )
    return out


def int_at_least(minimum: int, why: str = "") -> Callable[[str], int]:
    """An argparse `type`: an int >= minimum, else one error line saying so (and `why`)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < minimum:
            because = f" ({why})" if why else ""
            raise argparse.ArgumentTypeError(f"expected >= {minimum}{because}, got {value}")
        return value

    parse.__name__ = f"int >= {minimum}"
    return parse


def mark_output_dir(path: PathLike, marker: str) -> Path:
    """Creates folder `path` (and parents) and its marker file; returns the folder."""
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    marker_path(out, marker).write_text(f"written by {marker} (pcdet_ev)\n", encoding="utf-8")
    return out


def repo_path(path: PathLike) -> Path:
    """A path argument as given when absolute or existing, else relative to the repository root
    (so `cfgs/...` and `checkpoints/...` work from any working directory)."""
    from pcdet_ev.config.loader import ROOT_DIR

    p = Path(path).expanduser()
    return p if p.is_absolute() or p.exists() else ROOT_DIR / p
