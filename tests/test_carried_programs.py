"""benchmarks/carried_programs.py and gpu_session.sh's side of it: the demo generation's
compiled programs packed on the GPU machine, kept here within the carry's limit, and copied
into the next machine's compilation cache."""

import io
import os
import pathlib
import shutil
import subprocess
import sys
import tarfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import carried_programs  # noqa: E402

CARD = "NVIDIA_H100_80GB_HBM3"


def _repo(tmp_path: pathlib.Path) -> pathlib.Path:
    root = tmp_path / "repo"
    root.mkdir()
    subprocess.run(["git", "init", "-q"], cwd=root, check=True)
    (root / ".gitignore").write_text("/.whl/\n/.jaxcache/\n")
    (root / "code.py").write_bytes(b"x" * 1000)
    subprocess.run(["git", "add", "."], cwd=root, check=True)
    (root / ".whl").mkdir()
    (root / ".whl" / "site.tar.xz").write_bytes(b"w" * 2000)
    return root


def _tar(path: pathlib.Path, files: dict) -> pathlib.Path:
    with tarfile.open(path, "w") as tar:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return path


def test_keep_carries_the_first_suites_programs_that_fit_and_fit_drops_more_as_the_tree_grows(tmp_path):
    root = _repo(tmp_path)
    cost = carried_programs.file_cost
    assert (cost(0), cost(1), cost(512), cost(513)) == (512, 1024, 1024, 1536)  # a tar's header and padding
    base = carried_programs.tree_bytes(root) + cost(2000)
    assert base == cost(1000) + cost(len("/.whl/\n/.jaxcache/\n")) + cost(2000)  # the tree, untracked .gitignore, .whl
    sizes = {"e_spatial": 300, "e_spatial_init": 50, "e_object": 300, "e_goal": 300, "e_long": 300}  # 1024 B each
    tar = _tar(tmp_path / "generation_programs.tar", {
        # in the order the compiles ended, not the suites' order
        "generation_programs.txt": b"long e_long\nspatial e_spatial e_spatial_init\nobject e_object\ngoal e_goal\n",
        "card_slug": f"{CARD}\n".encode(), "stray": b"s" * 10,
        **{name: b"p" * size for name, size in sizes.items()}})
    margin, manifest = 100, 1024  # the manifest travels with the programs (under 512 B here)
    limit = base + margin + manifest + 2048 + 1024 + 1023
    report = carried_programs.keep(tar, root, limit=limit, margin=margin)
    folder = root / ".jaxcache" / CARD
    assert report["cards"][CARD] == {"kept": ["spatial", "object"], "dropped": ["goal", "long"], "bytes": 3072,
                                     "room_left_bytes": 1023}
    assert sorted(p.name for p in folder.iterdir()) == ["e_object", "e_spatial", "e_spatial_init", "manifest.txt"]
    assert (folder / "manifest.txt").read_text() == "spatial e_spatial e_spatial_init\nobject e_object\n"
    (root / "notes.md").write_bytes(b"n" * 400)  # the tree grew (1024 B): object's program no longer fits
    report = carried_programs.fit(root, limit=limit, margin=margin)
    assert report["cards"][CARD]["kept"] == ["spatial"] and sorted(p.name for p in folder.iterdir()) == [
        "e_spatial", "e_spatial_init", "manifest.txt"]
    report = carried_programs.fit(root, limit=base, margin=margin)  # no room at all
    assert report["cards"][CARD]["kept"] == [] and [p.name for p in folder.iterdir()] == ["manifest.txt"]


def test_a_later_keep_replaces_the_suites_it_names_and_keeps_those_answered_from_the_cache(tmp_path):
    """The next session's watch names only the suites its cache did not answer: those
    replace their earlier programs, and the carried ones that served stay."""
    root = _repo(tmp_path)
    card = {"card_slug": CARD.encode()}
    carried_programs.keep(_tar(tmp_path / "a.tar", {
        "generation_programs.txt": b"spatial e_spatial\nobject e_object\n", **card,
        "e_spatial": b"1", "e_object": b"2"}), root)
    report = carried_programs.keep(_tar(tmp_path / "b.tar", {  # spatial loaded; object compiled anew
        "generation_programs.txt": b"object e_object_new\ngoal e_goal\n", **card,
        "e_object_new": b"3", "e_goal": b"4"}), root)
    folder = root / ".jaxcache" / CARD
    assert report["cards"][CARD]["kept"] == ["spatial", "object", "goal"]
    assert sorted(p.name for p in folder.iterdir()) == ["e_goal", "e_object_new", "e_spatial", "manifest.txt"]
    assert (folder / "manifest.txt").read_text() == "spatial e_spatial\nobject e_object_new\ngoal e_goal\n"


def test_each_cards_programs_are_fitted_to_the_room_alone(tmp_path):
    """A call carries one card's folder (the card its kind is likeliest to get), so two
    cards' programs that each fit are both kept, though together they would not."""
    root = _repo(tmp_path)
    h100, h200 = "NVIDIA_H100_80GB_HBM3", "NVIDIA_H200"
    room = 1024 + 2048  # a manifest and one suite's two programs, each counted as 1024 B
    limit = carried_programs.tree_bytes(root) + carried_programs.file_cost(2000) + 100 + room
    for card in (h100, h200):
        report = carried_programs.keep(_tar(tmp_path / f"{card}.tar", {
            "generation_programs.txt": b"spatial e_a e_b\nobject e_c\n", "card_slug": card.encode(),
            "e_a": b"a" * 300, "e_b": b"b" * 300, "e_c": b"c" * 300}), root, limit=limit, margin=100)
    assert {c: (r["kept"], r["dropped"], r["room_left_bytes"]) for c, r in report["cards"].items()} == {
        h100: (["spatial"], [], 0), h200: (["spatial"], ["object"], 0)}  # H100's object was dropped by its keep
    assert report["room_bytes"] == room
    for card in (h100, h200):
        assert sorted(p.name for p in (root / ".jaxcache" / card).iterdir()) == ["e_a", "e_b", "manifest.txt"]


def test_keep_refuses_a_tar_that_is_not_a_watchs(tmp_path):
    root = _repo(tmp_path)
    with pytest.raises(SystemExit, match="no card_slug"):
        carried_programs.keep(_tar(tmp_path / "t.tar", {"generation_programs.txt": b"spatial e\n"}), root)
    with pytest.raises(SystemExit, match="bad card name"):
        carried_programs.keep(_tar(tmp_path / "u.tar", {"generation_programs.txt": b"spatial e\n",
                                                         "card_slug": b"../x"}), root)


def _card_slug() -> str:
    name = ""
    if shutil.which("nvidia-smi"):
        name = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                              text=True).stdout.splitlines()[:1]
        name = name[0] if name else ""
    return "".join(c if c.isalnum() else "_" for c in (name or "cpu"))


def test_a_watch_packs_the_generations_cache_entries_and_a_start_carries_them_in(tmp_path):
    """The watch packs the entries the data log names (and only those there), with its
    manifest, their keys and the card's name; `gpu_session.sh carry-in` copies a card's
    carried programs into the cache, keeping any entry already there; a later watch says
    whether they loaded."""
    logs, cache, out = tmp_path / "runs" / "logs", tmp_path / "cache", tmp_path / "out"
    for d in (logs, cache, out):
        d.mkdir(parents=True)
    (logs / "data-gpu-pilot.log").write_text(
        "compiling the generation rollouts of 3 suites side by side; each suite is generated once its own is compiled ...\n"
        "\nobject's generation rollout compiled at 70 s (cache entry jit__lambda-b-cache jit_init-c-cache)\n"
        "spatial:  50%|#####     | 100/200 [00:10<00:10,  9.0it/s]\r"
        "\nspatial's generation rollout compiled at 80 s (cache entry jit__lambda-a-cache)\n"
        + _key_line("spatial", "a") +
        "\ngoal's generation rollout compiled at 90 s (nothing new in the persistent cache)\n"
        "\nlong's generation rollout compiled at 95 s (cache entry jit__lambda-gone-cache)\n")
    for name in ("jit__lambda-a-cache", "jit__lambda-b-cache", "jit_init-c-cache", "jit_train-d-cache"):
        (cache / name).write_bytes(name.encode())
    env = {**{k: v for k, v in os.environ.items() if k not in ("BUDGET",)}, "LOG": str(tmp_path / "log"),
           "RUNS": str(tmp_path / "runs"), "OUT": str(out), "DRIFTJAX_JAX_CACHE": str(cache),
           "CARRIED": str(tmp_path / "carried")}
    script = str(ROOT / "benchmarks" / "gpu_session.sh")
    subprocess.run(["bash", script, "watch", "0"], capture_output=True, text=True, check=True, env=env)
    with tarfile.open(out / "generation_programs.tar") as tar:
        assert sorted(tar.getnames()) == ["card_slug", "generation_keys.txt", "generation_programs.txt",
                                          "jit__lambda-a-cache", "jit__lambda-b-cache", "jit_init-c-cache"]
        assert tar.extractfile("generation_keys.txt").read().decode() == _key_line("spatial", "a")
        assert tar.extractfile("generation_programs.txt").read().decode() == (
            "object jit__lambda-b-cache jit_init-c-cache\nspatial jit__lambda-a-cache\nlong jit__lambda-gone-cache\n")
        assert tar.extractfile("card_slug").read().decode().strip() == _card_slug()

    carried = tmp_path / "carried" / _card_slug()
    carried.mkdir(parents=True)
    (carried / "jit__lambda-e-cache").write_bytes(b"carried")
    (carried / "jit__lambda-a-cache").write_bytes(b"older copy")
    (carried / "manifest.txt").write_text("spatial jit__lambda-e-cache\n")
    result = subprocess.run(["bash", script, "carry-in"], capture_output=True, text=True, check=True, env=env)
    assert f"carried 2 compiled generation programs from {carried}" in result.stdout
    assert (cache / "jit__lambda-e-cache").read_bytes() == b"carried"
    assert (cache / "jit__lambda-a-cache").read_bytes() == b"jit__lambda-a-cache"  # not overwritten
    assert not (cache / "manifest.txt").exists()
    (carried / "keys.txt").write_text(_key_line("spatial", "e", backend="44444444"))
    watched = subprocess.run(["bash", script, "watch", "0"], capture_output=True, text=True, check=True, env=env)
    assert ("== carried programs\nspatial: missed the carried program; the keys differ in backend version\n"
            in watched.stdout), watched.stdout


def _key_line(suite: str, digest: str, backend: str = "22222222") -> str:
    return f"{suite}'s generation cache key {digest}: computation 11111111, backend version {backend}\n"


def test_compare_says_which_carried_programs_loaded_and_what_differed_where_one_missed(tmp_path):
    """A suite whose key is the carried program's loaded; one whose key differs names the
    parts that differ (or, for programs kept before their parts were, only that it missed);
    a suite with nothing carried says so, though an old key line of it remains."""
    folder = tmp_path / CARD
    folder.mkdir()
    (folder / "manifest.txt").write_text("spatial jit__lambda-aa-cache\nobject jit__lambda-bb-cache\n"
                                         "goal jit__lambda-cc-cache jit_init-dd-cache\n")
    (folder / "keys.txt").write_text(_key_line("spatial", "aa") + _key_line("object", "bb") + _key_line("long", "ee"))
    log = ("\nspatial's generation rollout compiled at 9 s (nothing new in the persistent cache)\n"
           + _key_line("spatial", "aa") + _key_line("object", "b2", backend="33333333")
           + _key_line("goal", "dd").replace("\n", "\r") + _key_line("long", "ee"))
    assert carried_programs.compare(folder, log) == [
        "spatial: same key as the carried program's: loaded from the cache",
        "object: missed the carried program; the keys differ in backend version",
        "goal: same key as the carried program's: loaded from the cache",  # its parts were not kept
        "long: nothing carried"]
    assert carried_programs.compare(folder, log.replace("dd: ", "d3: ")
                                    )[2] == "goal: missed the carried program (its key's parts were not kept)"
    assert carried_programs.compare(folder, "no keys here\n") == []


def test_keep_keeps_each_programs_key_beside_it_and_fit_drops_it_with_the_program(tmp_path):
    root = _repo(tmp_path)
    card = {"card_slug": CARD.encode()}
    carried_programs.keep(_tar(tmp_path / "a.tar", {
        "generation_programs.txt": b"spatial e_spatial\nobject e_object\n", **card, "e_spatial": b"1", "e_object": b"2",
        "generation_keys.txt": (_key_line("spatial", "a1") + "noise\n" + _key_line("object", "b1")).encode()}), root)
    folder = root / ".jaxcache" / CARD
    assert (folder / "keys.txt").read_text() == _key_line("spatial", "a1") + _key_line("object", "b1")
    carried_programs.keep(_tar(tmp_path / "b.tar", {  # spatial loaded; object compiled anew, with another key
        "generation_programs.txt": b"object e_object2\n", **card, "e_object2": b"3",
        "generation_keys.txt": (_key_line("spatial", "a1") + _key_line("object", "b2")).encode()}), root)
    assert (folder / "keys.txt").read_text() == _key_line("spatial", "a1") + _key_line("object", "b2")
    limit = carried_programs.tree_bytes(root) + carried_programs.file_cost(2000) + 100 + 4 * 1024 - 1
    # room for the manifest, the keys and spatial's program (1024 B each), not object's too
    report = carried_programs.fit(root, limit=limit, margin=100)
    assert report["cards"][CARD]["kept"] == ["spatial"]
    assert (folder / "keys.txt").read_text() == _key_line("spatial", "a1")
    assert sorted(p.name for p in folder.iterdir()) == ["e_spatial", "keys.txt", "manifest.txt"]


def test_keep_also_keeps_the_parts_of_a_carried_program_that_loaded(tmp_path):
    """A tar of the suites compiled anew also names the keys of the carried ones that
    loaded: one whose parts were not kept gets them, as `keys` would give them."""
    root = _repo(tmp_path)
    folder = root / ".jaxcache" / CARD
    folder.mkdir(parents=True)
    (folder / "jit__lambda-aa-cache").write_bytes(b"1")
    (folder / "manifest.txt").write_text("spatial jit__lambda-aa-cache\n")  # kept before the parts were
    carried_programs.keep(_tar(tmp_path / "a.tar", {
        "generation_programs.txt": b"object jit__lambda-bb-cache\n", "card_slug": CARD.encode(),
        "jit__lambda-bb-cache": b"2",
        "generation_keys.txt": (_key_line("object", "bb") + _key_line("spatial", "aa")).encode()}), root)
    assert (folder / "keys.txt").read_text() == _key_line("spatial", "aa") + _key_line("object", "bb")


def test_keys_keeps_the_parts_of_the_carried_programs_that_loaded(tmp_path, capsys):
    """With no tar back (every carried program loaded), `keys` keeps the key lines of the
    suites whose digest names a carried entry, beside the lines kept before, in the
    manifest's order; a suite that missed or carried nothing adds no line. A later miss of
    such a program then names the part that differs."""
    folder = tmp_path / CARD
    folder.mkdir()
    (folder / "manifest.txt").write_text("spatial jit__lambda-aa-cache\nobject jit__lambda-bb-cache\n"
                                         "goal jit__lambda-cc-cache jit_init-dd-cache\n")
    (folder / "keys.txt").write_text(_key_line("object", "bb"))
    log = (_key_line("goal", "c2") + _key_line("spatial", "aa").replace("\n", "\r")
           + _key_line("long", "ee") + "spatial's generation rollout compiled at 9 s\n")
    assert carried_programs.keys(folder, log) == ["spatial"]
    assert (folder / "keys.txt").read_text() == _key_line("spatial", "aa") + _key_line("object", "bb")
    assert carried_programs.keys(folder, _key_line("goal", "dd")) == ["goal"]  # goal's second entry
    assert (folder / "keys.txt").read_text().splitlines()[-1] == _key_line("goal", "dd").strip()
    later = _key_line("spatial", "a9", backend="44444444")
    assert carried_programs.compare(folder, later) == [
        "spatial: missed the carried program; the keys differ in backend version"]

    log_path = tmp_path / "generation_keys.txt"
    log_path.write_text(_key_line("long", "ee"))
    carried_programs.main(["keys", str(folder), str(log_path)])
    assert "kept the key parts of none (no suite of" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no manifest.txt"):
        carried_programs.main(["keys", str(tmp_path), str(log_path)])
