"""The ``--out DIR`` of a benchmark script, checked and created before it measures anything.

A measurement can take minutes of device time; an ``--out`` that cannot be written (a
``.json`` name where a folder is meant, or a path that is already a file) must fail at
start-up, not after the figures are taken and then lost.
"""

from __future__ import annotations

import pathlib

# A name with one of these endings is taken for a file the user meant to write, not a folder.
_FILE_SUFFIXES = (".json", ".jsonl", ".md", ".csv", ".txt")


def output_dir(path: str | pathlib.Path, writes: str) -> pathlib.Path:
    """Creates ``path`` (and its parents) as the folder a script writes ``writes`` into.

    Args:
      path: the ``--out`` argument.
      writes: what goes into the folder, for the error message (e.g. ``"latency.json"``).

    Returns the folder. Raises SystemExit, with a message naming ``--out``, when ``path``
    names a file (by its ending, or because a file is there).
    """
    out = pathlib.Path(path)
    if out.suffix.lower() in _FILE_SUFFIXES:
        raise SystemExit(f"--out {path}: names a folder for {writes}, not a {out.suffix} file")
    if out.exists() and not out.is_dir():
        raise SystemExit(f"--out {path}: exists and is not a folder (for {writes})")
    out.mkdir(parents=True, exist_ok=True)
    return out
