"""The paper grid's tables: the results file's records aggregated over seeds, the methods
and ablation tables (per suite and overall, NFE and latency columns), the paper's claims
tested on the pooled episodes, the chunk diagnostics' per-channel figures, and the bar chart,
written between markers into docs/results.md (`python benchmarks/paper_table.py table`).
"""

from __future__ import annotations

import json
import os
import pathlib
import statistics

from grid_cells import (ABLATION_ROWS, BUDGETS, CELLS, DIAGNOSTICS, MAIN_ROWS, SUITES, Row, read_results,
                        record_demonstrator)


def mean_std(values: list[float]) -> tuple[float, float | None]:
    """Mean and sample standard deviation (None for a single value)."""
    if not values:
        raise ValueError("no values")
    return statistics.fmean(values), (statistics.stdev(values) if len(values) > 1 else None)


def fmt_pct(values: list[float]) -> str:
    if not values:
        return "—"
    m, s = mean_std([100 * v for v in values])
    return f"{m:.1f}" if s is None else f"{m:.1f} ± {s:.1f}"


def aggregate(records: list[dict], budget: str, demonstrator: int | None = None) -> dict[str, dict]:
    """Per row: seeds, per suite/overall the list of success rates (one per seed),
    "raised": the overall rate of episodes that raised the task's object (seeds whose record
    has it; results from before the milestone existed lack it), "counts": per seed the
    overall episode counts (`episode_counts`), and "diagnostics": the chunk-diagnostics
    reports of the seeds whose record has one.

    The first record of a (row, seed) counts; repeats (a parent retrained on another
    machine so its children could start) are ignored. ``demonstrator``: only records whose
    runs learned from that demonstrator version's demos (None: all; never mix two in a table).
    """
    rows: dict[str, dict] = {}
    seen = set()
    for r in records:
        if r["budget"] != budget or r.get("repeat") or (r["row"], r["seed"]) in seen:
            continue
        if demonstrator is not None and record_demonstrator(r) != demonstrator:
            continue
        seen.add((r["row"], r["seed"]))
        entry = rows.setdefault(r["row"], {"seeds": [], "nfe": r["nfe"], "overall": [], "raised": [], "counts": {},
                                           "devices": set(), "diagnostics": [], **{s: [] for s in SUITES}})
        if r.get("chunk_diagnostics"):
            entry["diagnostics"].append({**r["chunk_diagnostics"], "seed": r["seed"]})
        entry["seeds"].append(r["seed"])
        entry["overall"].append(r["overall"]["rate"])
        entry["counts"][r["seed"]] = episode_counts(r["overall"])
        if "raised" in r["overall"]:
            entry["raised"].append(r["overall"]["raised"] / r["overall"]["episodes"])
        entry["devices"].add(r["device"])
        for s in SUITES:
            if s in r["suites"]:
                entry[s].append(r["suites"][s]["rate"])
    return rows


MILESTONE_COUNTS = ("successes", "moved", "raised")


def episode_counts(overall: dict) -> dict:
    """A record's overall counts: episodes and each of ``MILESTONE_COUNTS`` (None where the
    record predates the milestone; successes from the rate when only it is kept)."""
    counts = {"episodes": overall["episodes"], **{k: overall.get(k) for k in MILESTONE_COUNTS}}
    if counts["successes"] is None:
        counts["successes"] = round(overall["rate"] * overall["episodes"])
    return counts


Z_CRITICAL = 1.96  # two-sided 5 %


def claims_table(agg: dict) -> str:
    """Markdown: each of the paper's claims (`cpu_study.CLAIMS`: the claim, the row it says
    does better, the other row) tested on the seeds both of its rows have, their episodes
    pooled: per milestone the two counts and z, the two-proportion z of the row the paper
    says does better against the other (positive: the paper's way round), and a verdict on
    success: holds (z >= 1.96), reversed (z <= -1.96) or level."""
    from cpu_study import CLAIMS, two_proportion_z  # benchmarks/cpu_study.py: the CPU studies test the same claims

    by_name = rows_by_name()
    head = "| claim | rows (better : other) | seeds | " + " | ".join(MILESTONE_COUNTS) + " | on success |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for claim, better, other in CLAIMS:
        rows = f"{by_name[better].label} : {by_name[other].label}"
        seeds = sorted(set(agg.get(better, {}).get("counts", {})) & set(agg.get(other, {}).get("counts", {})))
        if not seeds:
            lines.append(f"| {claim} | {rows} | none yet | " + " | ".join("—" for _ in MILESTONE_COUNTS) + " | — |")
            continue
        cells, verdict = [], "—"
        for k in MILESTONE_COUNTS:
            a = [agg[better]["counts"][s] for s in seeds]
            b = [agg[other]["counts"][s] for s in seeds]
            if any(c[k] is None for c in a + b):
                cells.append("—")
                continue
            hits_a, n_a = sum(c[k] for c in a), sum(c["episodes"] for c in a)
            hits_b, n_b = sum(c[k] for c in b), sum(c["episodes"] for c in b)
            z = two_proportion_z(hits_a, n_a, hits_b, n_b)
            cells.append(f"{hits_a} : {hits_b} of {n_a} (z = {z:+.1f})".replace("-", "−"))
            if k == "successes":
                verdict = "holds" if z >= Z_CRITICAL else "reversed" if z <= -Z_CRITICAL else "level"
        lines.append(f"| {claim} | {rows} | {','.join(map(str, seeds))} | " + " | ".join(cells) + f" | {verdict} |")
    return "\n".join(lines)


def latency_ms(latency: dict | None, key: str) -> str:
    """Median end-to-end chunk latency (ms) at batch 1 from benchmarks/latency.py's JSON."""
    if not latency:
        return "—"
    for run in latency.get("runs", []):
        if key in run:
            return f"{run[key]['total']['median_ms']:.2f}"
    return "—"


def rows_by_name() -> dict[str, Row]:
    return {row.name: row for cell in CELLS.values() for row in cell.rows}


def markdown_table(agg: dict, names: tuple[str, ...], latency: dict | None) -> str:
    by_name = rows_by_name()
    head = "| method | NFE | latency (ms) | " + " | ".join(SUITES) + " | overall | raised | seeds |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for name in names:
        row = by_name[name]
        e = agg.get(name)
        if e is None:
            lines.append(f"| {row.label} | {row.nfe} | {latency_ms(latency, row.latency_key)} | "
                         + " | ".join("—" for _ in SUITES) + " | — | — | none yet |")
            continue
        # Only when every seed has it: a mean over a subset of the seeds would mislead.
        raised = fmt_pct(e["raised"]) if len(e["raised"]) == len(e["seeds"]) else "—"
        lines.append(f"| {row.label} | {row.nfe} | {latency_ms(latency, row.latency_key)} | "
                     + " | ".join(fmt_pct(e[s]) for s in SUITES)
                     + f" | **{fmt_pct(e['overall'])}** | {raised} | {','.join(map(str, sorted(e['seeds'])))} |")
    return "\n".join(lines)


# The per-channel figures of the cells' chunk diagnostics that the analysis reads, each a
# function of one report giving one value per channel (None where undefined).
DIAGNOSTIC_FIGURES = (
    ("amplitude ratio: the chunks' swing about the demos' mean over the demos' own (1: as wide, "
     "below 1: damped)", lambda d: d["amplitude_ratio"]),
    ("nearest sibling over nearest other demo: how close the closest of a condition's chunks comes "
     "to its demo, against demos of other conditions (below 1: the demo's mode is covered)",
     lambda d: [a / b if b else None for a, b in zip(d["nearest_sibling"], d["nearest_other_demo"])]),
    ("instruction effect: how far swapping the instruction moves the chunks, over the demos' "
     "spread (0: the instruction is ignored)", lambda d: (d.get("instruction_swap") or {}).get("effect")),
    ("PDTD's gradient share: each channel's part of the squared gradient the PDTD loss would send "
     "to these chunks (1/7 = 0.14 when even; close to 1 / ruler², docs/drifting.md)",
     lambda d: d.get("pdtd_grad_share")),
)


def diagnostics_tables(agg: dict, names: tuple[str, ...]) -> str:
    """Markdown: for each of ``DIAGNOSTIC_FIGURES`` a table of rows × action channels, the
    mean over the seeds whose diagnosis has that figure (listed in the last column); a figure
    no diagnosis has (older reports lack the newer ones) is left out, and "" when no row has
    a diagnosis."""
    present = [n for n in names if agg.get(n, {}).get("diagnostics")]
    if not present:
        return ""
    by_name = rows_by_name()
    channels = agg[present[0]]["diagnostics"][0]["channels"]
    head = "| method | " + " | ".join(f"`{c}`" for c in channels) + " | seeds |"
    out = []
    for title, figure in DIAGNOSTIC_FIGURES:
        if all(figure(d) is None for name in present for d in agg[name]["diagnostics"]):
            continue
        lines = [f"{title[0].upper()}{title[1:]}.", "", head, "|" + "---|" * (head.count("|") - 1)]
        for name in present:
            # Name only the seeds whose report has this figure: an older report diagnosed the
            # cell but lacks the newer figures, and the mean is over the seeds named here.
            per_seed = {d["seed"]: v for d in agg[name]["diagnostics"] if (v := figure(d)) is not None}
            cells = []
            for i in range(len(channels)):
                vals = [v[i] for v in per_seed.values() if v[i] is not None]
                cells.append(f"{statistics.fmean(vals):.2f}" if vals else "—")
            seeds = ",".join(str(s) for s in sorted(per_seed)) or "—"
            lines.append(f"| {by_name[name].label} | " + " | ".join(cells) + f" | {seeds} |")
        out.append("\n".join(lines))
    return "\n\n".join(out)


def bar_chart(agg: dict, names: tuple[str, ...], path: pathlib.Path, title: str) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:
        raise SystemExit("the chart needs matplotlib: pip install -e '.[bench]'") from err
    present = [n for n in names if n in agg]
    means = [100 * statistics.fmean(agg[n]["overall"]) for n in present]
    stds = [100 * statistics.stdev(agg[n]["overall"]) if len(agg[n]["overall"]) > 1 else 0.0 for n in present]
    fig, ax = plt.subplots(figsize=(max(4, 1.1 * len(present) + 1), 3.6), dpi=120)
    colors = ["#d62728" if n.startswith(("drift-pdtd", "post-fresh")) else "#1f77b4" for n in present]
    ax.bar(range(len(present)), means, yerr=stds, capsize=4, color=colors)
    ax.set_xticks(range(len(present)), present, rotation=30, ha="right", fontsize=8)  # row names: short, exact
    ax.set_ylabel("success rate, all suites (%)")
    ax.set_title(title, fontsize=9)
    ax.set_ylim(0, max([10.0] + [m + s + 5 for m, s in zip(means, stds)]))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


BEGIN, END = "<!-- paper-table:begin -->", "<!-- paper-table:end -->"


def make_tables(args) -> int:
    records = read_results(pathlib.Path(args.results))
    versions = sorted({record_demonstrator(r) for r in records if r["budget"] == args.budget})
    demonstrator = args.demonstrator if args.demonstrator is not None else max(versions, default=None)
    agg = aggregate(records, args.budget, demonstrator)
    if not agg:
        raise SystemExit(f"no results for budget {args.budget!r} (demonstrator {demonstrator}) in {args.results}")
    others = sum(r["budget"] == args.budget and record_demonstrator(r) != demonstrator for r in records)
    latency = json.loads(pathlib.Path(args.latency).read_text()) if args.latency else None
    out, chart = pathlib.Path(args.out), pathlib.Path(args.chart).resolve()
    devices = sorted(set().union(*(e["devices"] for e in agg.values())))
    b = BUDGETS[args.budget]
    o = b["overrides"]
    budget_line = (
        f"Budget `{args.budget}`: preset `{o['model.preset']}`, {o['model.image_size']} px cameras, "
        f"{o['data.generate_episodes_per_task']} demos per task ({o['data.generate_suites']} suites), "
        f"{o['train.steps']} steps at batch {o['train.batch_size']}, G = {o['drift.num_siblings']}, lr {o['train.lr']}, "
        f"{b['episodes_per_task']} evaluation episodes per task per seed. Trained and evaluated on: "
        f"{', '.join(devices)}. Demonstrations by the scripted demonstrator of version {demonstrator} "
        f"(driftjax/envs/expert.py)" + (f"; {others} record(s) of this budget from another version's demos "
                                        "are left out." if others else ".")
    )
    lat_line = ""
    if latency:
        lat_line = (f"Latency: median end-to-end chunk time at batch 1 (`benchmarks/latency.py`, "
                    f"{latency.get('device')}, {latency.get('dtype')}, {latency.get('image_size')} px, "
                    f"H = {latency['runs'][0].get('horizon')}).")
    diag, size = diagnostics_tables(agg, tuple(dict.fromkeys(MAIN_ROWS + ABLATION_ROWS))), b.get("diagnostics", DIAGNOSTICS)
    diag_section = [f"### What the chunks look like (`benchmarks/chunk_diagnostics.py` on each cell's final checkpoint, "
                    f"sampled as its row is: {size['batch']} training frames × {size['siblings']} chunks, normalized "
                    "units)", diag] if diag else []
    body = "\n\n".join([
        budget_line,
        "Success rate (%), mean ± sample std over seeds. raised: the share of all episodes (%) in which "
        "the task's object was lifted, a progress milestone (docs/evaluate.md); — where a seed was "
        "recorded before the milestone existed.",
        "### Methods (paper Table I); every row trained from scratch at the budget, but the last, post-trained "
        "from the flow run of its seed as the paper's DriftingVLA is (the budget's steps twice over, in all)",
        markdown_table(agg, MAIN_ROWS, latency),
        "### Post-training ablation (paper Table III); post-trained rows start from the flow run "
        "of the same seed and train the same number of steps again",
        markdown_table(agg, ABLATION_ROWS, latency),
        lat_line,
        "### The claims, tested (each claim's two rows on the seeds both have, episodes pooled; z: two-proportion, "
        "positive where the paper's row does better)",
        claims_table(agg),
        f"![overall success per method]({os.path.relpath(chart, out.resolve().parent)})",
        *diag_section,
    ])
    bar_chart(agg, tuple(dict.fromkeys(MAIN_ROWS + ABLATION_ROWS)), chart, f"tabletop suites, budget {args.budget}")
    text = out.read_text() if out.is_file() else "# Results\n\n" + BEGIN + "\n" + END + "\n"
    if BEGIN not in text or END not in text:
        text += f"\n{BEGIN}\n{END}\n"
    pre, rest = text.split(BEGIN, 1)
    _, post = rest.split(END, 1)
    out.write_text(pre + BEGIN + "\n" + body + "\n" + END + post)
    print(body)
    print(f"wrote {out} and {chart}")
    return 0
