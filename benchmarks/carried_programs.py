"""Keeps the demo generation's compiled programs for the next GPU machine of the same kind.

Each fresh GPU machine compiles the dataset's four MJX generation rollouts before it can
generate a demo: 92-181 s of an H100 session's 1,800 (docs/results.md, "Running the GPU
grid"). JAX's persistent cache can load them instead, but a fresh machine starts with an
empty cache, and a call carries at most 64 MiB of working tree, packages included. So:

* on the GPU machine, `gpu_session.sh watch` packs the cache entries the generation wrote
  (each named in the data log beside its suite) into ``$OUT/generation_programs.tar``;
* here, ``keep TAR`` puts them in ``.jaxcache/<card>/`` (git-ignored), as many as the
  carry's limit leaves room for beside the tree and ``.whl``, in the suites' order of
  generation (the first suite's program saves the most: the later suites' compiles run
  beside the earlier suites' generation);
* the next call names one card's folder in its carry (``.jaxcache/<card>``: the card its
  kind is likeliest to get, since the room holds about one card's first two suites), and
  `gpu_session.sh` copies that card's programs into the cache before the dataset compiles.
  JAX checks each entry's key (the program, jax's version, the card kind) and compiles
  afresh on a miss, so a card of another kind only loses the carry's room.

Each card's folder is fitted to the room on its own, as it travels alone. ``fit`` drops
programs again when the tree has grown past the room; run it before a call.

Each suite's key and the parts jax hashed into it (the computation, the backend's version,
the accelerator's config, ...) come in the data log too and are kept beside the programs
(``keys.txt``); ``compare`` sets a machine's against the carried ones, and `gpu_session.sh
watch` prints it: which programs loaded, and for those that missed, what differed. A
watch packs no tar when every carried program loaded (nothing new was compiled); ``keys``
then keeps the parts of those that loaded from the session's ``generation_keys.txt``.

usage: python benchmarks/carried_programs.py keep runs/cpu43/N/generation_programs.tar
       python benchmarks/carried_programs.py fit
       python benchmarks/carried_programs.py compare .jaxcache/NVIDIA_H100_80GB_HBM3 runs/paper/logs/data-gpu-pilot.log
       python benchmarks/carried_programs.py keys .jaxcache/NVIDIA_H100_80GB_HBM3 runs/session/generation_keys.txt
"""

from __future__ import annotations

import argparse
import pathlib
import re
import subprocess
import sys
import tarfile

ROOT = pathlib.Path(__file__).resolve().parents[1]
LIMIT_BYTES = 64 * 2**20  # what one device call carries: tree, untracked files and carried paths
MARGIN_BYTES = 2**19  # the tree may grow a little between `fit` and a call: run `fit` just before
CARRIED = (".whl",)  # the other carried paths (benchmarks/device_site.sh's packages)
MANIFEST = "manifest.txt"  # "<suite> <entry> [<entry> ...]" per line, in generation order
KEYS = "keys.txt"  # the data log's key lines of the kept programs ("<suite>'s generation cache key ...")
KEY_LINE = re.compile(r"^([A-Za-z0-9_]+)'s generation cache key ([0-9a-f]+): (.*)$")  # driftjax.train.KEY_LINE


def file_cost(size: int) -> int:
    """What a file of ``size`` bytes counts towards a call's limit, as a tar of the tree
    measures it: a 512-byte header and the contents padded to 512 bytes. The tool counts more
    than the bytes: it refused a call of 63.3 MiB of file contents, 64.15 MiB counted so
    (session 42); its own rule is not documented, so this is the stricter guess that
    explains the refusal."""
    return 512 + -(-size // 512) * 512


def _size(path: pathlib.Path) -> int:
    if path.is_file():
        return file_cost(path.stat().st_size)
    return sum(file_cost(p.stat().st_size) for p in path.rglob("*") if p.is_file()) if path.is_dir() else 0


def tree_bytes(root: pathlib.Path) -> int:
    """Bytes of the files a call sends besides its carry: tracked, and untracked but not ignored."""
    names = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"], cwd=root,
                           capture_output=True, check=True).stdout.split(b"\0")
    return sum(_size(root / name.decode()) for name in names if name and (root / name.decode()).is_file())


def parse_manifest(text: str) -> dict[str, list[str]]:
    """``{suite: [entry, ...]}`` from manifest lines ("<suite> <entry> [<entry> ...]")."""
    return {fields[0]: fields[1:] for fields in (line.split() for line in text.splitlines()) if fields}


def read_manifest(folder: pathlib.Path) -> list[tuple[str, list[str]]]:
    """``[(suite, [entry, ...]), ...]`` in the suites' order of generation."""
    path = folder / MANIFEST
    rows = parse_manifest(path.read_text()) if path.exists() else {}
    from driftjax.envs.tasks import SUITE_NAMES  # noqa: PLC0415 (the order the dataset generates them in)

    rank = {name: i for i, name in enumerate(SUITE_NAMES)}
    return sorted(rows.items(), key=lambda row: rank.get(row[0], len(rank)))


def _key_matches(text: str):
    """The `KEY_LINE` matches of ``text``'s lines (a progress bar's carriage returns split lines too)."""
    return (match for line in text.replace("\r", "\n").splitlines() if (match := KEY_LINE.match(line.strip())))


def parse_keys(text: str) -> dict[str, tuple[str, dict[str, str]]]:
    """``{suite: (digest, {part: its first hex digits})}`` from the key lines of a data log
    or a ``keys.txt`` (a suite's last line wins; lines that are not key lines are skipped)."""
    return {suite: (digest, dict(part.rsplit(" ", 1) for part in parts.split(", ") if " " in part))
            for suite, digest, parts in (match.groups() for match in _key_matches(text))}


def key_lines(text: str, suites) -> list[str]:
    """The key lines of ``text`` (each ending in a newline) whose suite is in ``suites``."""
    return [match.group(0) + "\n" for match in _key_matches(text) if match.group(1) in suites]


def read_keys(folder: pathlib.Path) -> str:
    """``folder``'s ``keys.txt`` ("" where none was kept)."""
    return (folder / KEYS).read_text() if (folder / KEYS).is_file() else ""


def write_keys(folder: pathlib.Path, lines: list[str]) -> None:
    """``folder``'s ``keys.txt`` as ``lines``; none left: no file (it would only take room)."""
    if lines:
        (folder / KEYS).write_text("".join(lines))
    elif (folder / KEYS).is_file():
        (folder / KEYS).unlink()


def prune_keys(folder: pathlib.Path, suites) -> None:
    """Keeps the key lines of ``suites`` only (those whose programs the folder still holds)."""
    write_keys(folder, key_lines(read_keys(folder), set(suites)))


def entry_digest(entry: str) -> str:
    """The key's digest in a cache entry's name (``jit__lambda-<digest>-cache``)."""
    return entry.removesuffix("-cache").rsplit("-", 1)[-1]


def loaded_key_lines(rows, log_text: str) -> list[str]:
    """The key lines of ``log_text`` whose suite's program loaded from the ``(suite, [entry,
    ...])`` rows carried: the key's digest names one of that suite's entries."""
    carried = {suite: {entry_digest(entry) for entry in entries} for suite, entries in rows}
    return [match.group(0) + "\n" for match in _key_matches(log_text)
            if match.group(2) in carried.get(match.group(1), ())]


def _by_suite(lines: list[str]) -> dict[str, str]:
    """``{suite: its key line}`` (a suite's last line wins)."""
    return {KEY_LINE.match(line).group(1): line for line in lines}


def keys(folder: pathlib.Path, log_text: str, kept: list[str] | None = None) -> list[str]:
    """Keeps in ``folder``'s ``keys.txt`` the key line of each carried suite whose program
    loaded on the machine that wrote ``log_text`` (its parts, unknown for programs kept
    before session 50, are then that machine's), beside the ``kept`` lines (default: the
    file's own); returns those suites, in the manifest's order."""
    rows = read_manifest(folder)
    if kept is None:
        kept = key_lines(read_keys(folder), {suite for suite, _ in rows})
    loaded = _by_suite(loaded_key_lines(rows, log_text))
    lines = _by_suite(kept) | loaded
    write_keys(folder, [lines[suite] for suite, _ in rows if suite in lines])
    return [suite for suite, _ in rows if suite in loaded]


def compare(carried: pathlib.Path, log_text: str) -> list[str]:
    """One line per suite the data log keyed: whether this machine's key is the carried
    program's (it loaded), and if not, which parts of the key differ; where the carried
    programs' parts were not kept (before session 50), only that it missed."""
    carried_keys = parse_keys(read_keys(carried))
    manifest = parse_manifest((carried / MANIFEST).read_text()) if (carried / MANIFEST).is_file() else {}
    lines = []
    for suite, (digest, parts) in parse_keys(log_text).items():
        if not manifest.get(suite):  # a key line alone carries no program
            lines.append(f"{suite}: nothing carried")
            continue
        # Without the parts (kept before session 50), any of the suite's entries may be its rollout's.
        old_digests, old_parts = {entry_digest(entry) for entry in manifest[suite]}, {}
        if suite in carried_keys:
            old_digests, old_parts = {carried_keys[suite][0]}, carried_keys[suite][1]
        if digest in old_digests:
            lines.append(f"{suite}: same key as the carried program's: loaded from the cache")
        elif old_parts:
            differ = [p for p in dict.fromkeys([*old_parts, *parts]) if old_parts.get(p) != parts.get(p)]
            lines.append(f"{suite}: missed the carried program; the keys differ in {', '.join(differ) or 'no part'}")
        else:
            lines.append(f"{suite}: missed the carried program (its key's parts were not kept)")
    return lines


def manifest_text(rows) -> str:
    """``rows``: ``(suite, [entry, ...])`` pairs, as manifest lines."""
    return "".join(f"{suite} {' '.join(entries)}\n" for suite, entries in rows)


def write_manifest(folder: pathlib.Path, rows) -> None:
    (folder / MANIFEST).write_text(manifest_text(rows))


def programs_that_fit(sizes: list[int], room: int) -> int:
    """How many of the programs (in order, each all or nothing) fit in ``room`` bytes."""
    kept, used = 0, 0
    for size in sizes:
        if used + size > room:
            break
        kept, used = kept + 1, used + size
    return kept


def fit(root: pathlib.Path, limit: int = LIMIT_BYTES, margin: int = MARGIN_BYTES) -> dict:
    """Drops each card's last programs (its last suites') until a call carrying that card's
    folder (``.jaxcache/<card>``, beside ``.whl``) fits ``limit`` less ``margin``; writes the
    manifests back and returns, per card, what it kept, dropped and left of the room."""
    carried = root / ".jaxcache"
    base = tree_bytes(root) + sum(_size(root / name) for name in CARRIED)
    room = limit - margin - base
    report = {"tree_and_packages_bytes": base, "limit_bytes": limit, "margin_bytes": margin, "room_bytes": room,
              "cards": {}}
    for card in sorted(p for p in carried.iterdir() if p.is_dir()) if carried.is_dir() else []:
        rows = [(suite, [e for e in entries if (card / e).is_file()]) for suite, entries in read_manifest(card)]
        rows = [row for row in rows if row[1]]
        sizes = [sum(_size(card / e) for e in entries) for _, entries in rows]
        # the manifest travels too (the kept rows' is no longer), and the keys' few lines
        manifest = file_cost(len(manifest_text(rows))) + _size(card / KEYS)
        kept = programs_that_fit(sizes, max(room - manifest, 0))
        keeps = {MANIFEST, KEYS} | {e for _, entries in rows[:kept] for e in entries}
        for path in card.iterdir():  # a dropped suite's entries, and any the manifest does not name
            if path.name not in keeps:
                path.unlink()
        write_manifest(card, rows[:kept])
        prune_keys(card, {suite for suite, _ in rows[:kept]})
        used = sum(sizes[:kept]) + _size(card / MANIFEST) + _size(card / KEYS)
        report["cards"][card.name] = {"kept": [s for s, _ in rows[:kept]], "dropped": [s for s, _ in rows[kept:]],
                                      "bytes": sum(sizes[:kept]), "room_left_bytes": room - used}
    return report


def keep(tar_path: pathlib.Path, root: pathlib.Path, limit: int = LIMIT_BYTES, margin: int = MARGIN_BYTES) -> dict:
    """Unpacks a watch's ``generation_programs.tar`` into ``.jaxcache/<card>/``, then `fit`
    (which also deletes the files the manifest no longer names).

    A suite the tar names replaces that suite's earlier programs (compiled from older code,
    or the same). A suite it does not name keeps what was carried: its compile was answered
    from the cache, so those programs still serve; where one loaded, its key's line comes
    from the tar as `keys` gives it (the parts of programs kept without them)."""
    with tarfile.open(tar_path) as tar:
        names = set(tar.getnames())
        for needed in ("generation_programs.txt", "card_slug"):
            if needed not in names:
                sys.exit(f"{tar_path}: no {needed}; is it a gpu_session.sh watch's generation_programs.tar?")
        card = tar.extractfile("card_slug").read().decode().strip()
        if not card or "/" in card or card.startswith("."):
            sys.exit(f"{tar_path}: bad card name {card!r}")
        new = parse_manifest(tar.extractfile("generation_programs.txt").read().decode())
        folder = root / ".jaxcache" / card
        folder.mkdir(parents=True, exist_ok=True)
        rows = {suite: entries for suite, entries in read_manifest(folder) if suite not in new} | new
        entries = {e for suite_entries in new.values() for e in suite_entries}
        for member in tar.getmembers():
            if member.name in entries and member.isfile():
                (folder / member.name).write_bytes(tar.extractfile(member).read())
        write_manifest(folder, rows.items())
        # Each program's key, part by part (since session 50): the new suites' replace theirs,
        # and the carried suites that loaded get theirs from the tar as `keys` gives them.
        tar_keys = tar.extractfile("generation_keys.txt").read().decode() if "generation_keys.txt" in names else ""
        kept = key_lines(read_keys(folder), set(rows) - set(new)) + key_lines(tar_keys, set(new))
        keys(folder, tar_keys, kept)
    return fit(root, limit, margin)


def _print(report: dict) -> None:
    mb = 1e6
    print(f"tree and packages: {report['tree_and_packages_bytes'] / mb:.2f} MB of {report['limit_bytes'] / mb:.2f} "
          f"(margin {report['margin_bytes'] / mb:.2f})")
    print(f"room for one card's programs: {report['room_bytes'] / mb:.2f} MB")
    for card, row in report["cards"].items():
        print(f".jaxcache/{card}: {row['bytes'] / mb:.2f} MB, kept {', '.join(row['kept']) or 'none'}"
              + (f"; dropped {', '.join(row['dropped'])}" if row["dropped"] else "")
              + f"; room left {row['room_left_bytes'] / mb:.2f} MB (carry \".jaxcache/{card}\")")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    k = sub.add_parser("keep", help="unpack a watch's generation_programs.tar into .jaxcache/<card>/, then fit")
    k.add_argument("tar", type=pathlib.Path)
    sub.add_parser("fit", help="drop carried programs until the call fits its 64 MiB")
    c = sub.add_parser("compare", help="whether a data log's generation keys are the carried programs'")
    c.add_argument("carried", type=pathlib.Path, help=".jaxcache/<card>: the carried programs' folder")
    c.add_argument("data_log", type=pathlib.Path)
    y = sub.add_parser("keys", help="keep the key parts of the carried programs that loaded (no tar came back)")
    y.add_argument("carried", type=pathlib.Path, help=".jaxcache/<card>: the carried programs' folder")
    y.add_argument("data_log", type=pathlib.Path, help="a data log, or a watch's generation_keys.txt")
    for p in sub.choices.values():
        p.add_argument("--root", type=pathlib.Path, default=ROOT)
        p.add_argument("--limit-bytes", type=int, default=LIMIT_BYTES)
        p.add_argument("--margin-bytes", type=int, default=MARGIN_BYTES)
    args = parser.parse_args(argv)
    if args.command == "compare":
        lines = compare(args.carried, args.data_log.read_text(errors="replace"))
        print("\n".join(lines) if lines else f"{args.data_log}: no generation cache keys logged")
        return
    if args.command == "keys":
        if not (args.carried / MANIFEST).is_file():
            sys.exit(f"{args.carried}: no {MANIFEST}; is it a .jaxcache/<card> folder?")
        suites = keys(args.carried, args.data_log.read_text(errors="replace"))
        print(f"{args.carried / KEYS}: kept the key parts of {', '.join(suites) or 'none'}"
              + ("" if suites else f" (no suite of {args.data_log} loaded a carried program)"))
        return
    if args.command == "keep":
        report = keep(args.tar, args.root, args.limit_bytes, args.margin_bytes)
    else:
        report = fit(args.root, args.limit_bytes, args.margin_bytes)
    _print(report)


if __name__ == "__main__":
    main()
