"""tables.md: the shapes of the paper's Tables 4, 5 and 6 with its numbers beside ours, the
paired comparison of every run's settings, the open-loop probe and the failed cells."""

from __future__ import annotations

import itertools
from collections.abc import Iterable

from fastdp.bench import paper
from fastdp.bench.settings import DEFAULT_START, Setting, setting_fields
from fastdp.bench.stats import fewest_steps_within_ci, mean_std, paired, pooled_pair


def _ok(cells: Iterable[dict]) -> list[dict]:
    return [c for c in cells if not c.get("error")]


def _select(cells, **match) -> list[dict]:
    return [c for c in cells if all(c.get(k) == v for k, v in match.items())]


def _pct(cells: list[dict]) -> str:
    stats = mean_std([c["success_rate"] for c in cells])
    if stats is None:
        return "–"
    mean, std, n = stats
    return f"{100 * mean:.0f} ± {100 * std:.0f} (n={n})"


def _paper(value) -> str:
    return "–" if value is None else f"{value[0]} ± {value[1]}"


def _mean_ms(cells: list[dict]) -> float | None:
    values = [c["latency_p50_ms"] for c in cells if c.get("latency_p50_ms") is not None]
    return sum(values) / len(values) if values else None


def _ms(cells: list[dict]) -> str:
    ms = _mean_ms(cells)
    return "–" if ms is None else f"{ms:.1f}"


def _p(pair: dict | None) -> tuple[str, str]:
    if pair is None:
        return "–", "–"
    return f"{pair['delta']:+.0%}", f"{pair['p_value']:.2g}"


def _groups(cells: list[dict]) -> list[tuple[str, str]]:
    """(task, variant) in the order the cells first name them."""
    return list(dict.fromkeys((c["task"], c["variant"]) for c in cells))


def render_tables(cells: list[dict], name: str = "bench", header: dict | None = None) -> str:
    ok = _ok(cells)
    lines = [
        f"# fastdp bench: {name}",
        "",
        "Made by `fastdp bench`. Ours: mean ± std over training seeds (n) of each seed's success",
        "rate; `final`: the final EMA checkpoint over the cell's episodes (env seeds from",
        "eval_seed, the same episodes and noise for every setting); `top5`: mean of the best five",
        "20-episode evaluations during training (DP3's protocol, the paper's numbers). Paper: 3",
        "seeds, top5, on a GPU. Δ and p: paired on the same episodes (all seeds pooled), exact",
        "McNemar. Latency: policy call p50 per chunk on the machine below.",
        "",
        f"Machine: {(header or {}).get('machine', '–')}.",
    ]
    lines += _machines(ok)
    lines += _runs(ok) + _table4(ok) + _table5(ok) + _table6(ok) + _versus(ok) + _pairs(ok)
    lines += _probe(ok)
    lines += _failures(cells)
    return "\n".join(lines) + "\n"


def _machines(cells: list[dict]) -> list[str]:
    """Which runs each machine measured, when a resumed bench's cells come from more than one
    (their latencies, and a pairing across them, compare the machines too)."""
    runs: dict[str, dict[str, None]] = {}  # machine -> its runs, in the cells' order
    for c in cells:
        if c.get("machine"):
            runs.setdefault(c["machine"], {})[c["run"]] = None
    if len(runs) < 2:
        return []
    listed = "; ".join(f"{m}: {', '.join(names)}" for m, names in runs.items())
    return ["", f"Cells measured on different machines (compare across them with care): {listed}."]


def _runs(cells) -> list[str]:
    # evaluations: how many evaluations during training top5 picked its best five from
    lines = ["", "## Runs", "",
             "| run | backbone | T_p | epochs | steps | train min | evaluations | stopped |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for run in dict.fromkeys(c["run"] for c in cells if "recipe" in c):
        cell = next(c for c in cells if c["run"] == run and "recipe" in c)
        trained = cell["recipe"]["trained"]
        minutes = (trained.get("time_s") or 0) / 60
        top5 = [c for c in cells if c["run"] == run and c.get("protocol") == "top5"]
        evaluations = len(top5[0].get("evaluations", [])) if top5 else "–"
        lines.append(f"| {run} | {cell['backbone']} | {cell.get('horizon')} | "
                     f"{trained.get('epochs')} | {trained.get('steps')} | {minutes:.1f} | "
                     f"{evaluations} | {trained.get('stopped') or '–'} |")  # fmt: skip
    return lines


# Table 4's rows of ours: no warm-up, the paper's warm start, and fastdp's default start (what
# the evaluations during training, and so top5, use for a default config)
TABLE4_SETTINGS = ("cold-10", "warm-history-5", DEFAULT_START)


def _table4(cells) -> list[str]:
    lines = ["", "## Table 4 shape: success (%), T_p = 8", "",
             f"The paper's warm-up column stands beside both warm-history-5 (the paper's start) "
             f"and {DEFAULT_START} (fastdp's default: the same prior as a forward-process sample "
             "at 30% of the schedule).", "",
             "| task | variant | setting | paper | ours top5 | ours final | episodes | p50 ms |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for task, variant in _groups(cells):
        rows = _select(cells, task=task, variant=variant, horizon=8)
        for setting in TABLE4_SETTINGS:
            chosen = _select(rows, setting=setting)
            if not chosen:
                continue
            column = paper.table4_column(chosen[0]["backbone"], setting)
            value = paper.TABLE4.get(task, {}).get(column) if column else None
            final = _select(chosen, protocol="final")
            lines.append(
                f"| {task} | {variant} | {setting} | {_paper(value)} | "
                f"{_pct(_select(chosen, protocol='top5'))} | {_pct(final)} | "
                f"{final[0]['episodes'] if final else '–'} | {_ms(final)} |"
            )
    return lines


def _table5(cells) -> list[str]:
    lines = ["", "## Table 5 shape: success (%) by DDIM steps, warm-up (history prior) vs cold",
             "", "| task | variant | steps | paper w/ warm-up | ours warm-history-N | ours cold-N |"
             " Δ warm − cold | McNemar p | ours warm-history-N~0.3 (default) | Δ default − cold |"
             " McNemar p |", "|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for task, variant in _groups(cells):
        rows = _select(cells, task=task, variant=variant, protocol="final", backbone="mamba")
        for steps in (3, 5, 10):
            warm = _select(rows, setting=f"warm-history-{steps}")
            default = _select(rows, setting=f"warm-history-{steps}~0.3")
            cold = _select(rows, setting=f"cold-{steps}")
            if not warm and not cold and not default:
                continue
            delta, p = _p(pooled_pair(warm, cold))
            delta_default, p_default = _p(pooled_pair(default, cold))
            value = paper.TABLE5.get(task, {}).get(steps)
            lines.append(f"| {task} | {variant} | {steps} | {_paper(value)} | {_pct(warm)} | "
                         f"{_pct(cold)} | {delta} | {p} | {_pct(default)} | {delta_default} | "
                         f"{p_default} |")  # fmt: skip
    return lines


def _table6(cells) -> list[str]:
    lines = ["", "## Table 6 shape: success (%) by horizon, cold-10 (FastDP w/o warm-up)", "",
             "| task | variant | T_p | paper | ours top5 | ours final |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for task, variant in _groups(cells):
        rows = _select(cells, task=task, variant=variant, backbone="mamba", setting="cold-10")
        if not rows:
            continue
        horizon = rows[0]["horizon"]
        value = paper.TABLE6.get(task, {}).get(horizon)
        lines.append(f"| {task} | {variant} | {horizon} | {_paper(value)} | "
                     f"{_pct(_select(rows, protocol='top5'))} | "
                     f"{_pct(_select(rows, protocol='final'))} |")  # fmt: skip
    return lines


# the rows of the FastDP-vs-UNet table, where both backbones have them
VERSUS_SETTINGS = ("cold-10", "cold-5", DEFAULT_START, "cold-3")


def _versus(cells) -> list[str]:
    """Each Mamba variant against each UNet variant of a task, trained on the same budget:
    success and latency side by side, paired on the seeds both have."""
    lines = ["", "## FastDP (Mamba) vs UNet at the same training budget", "",
             "Each run trains on the same wall-clock budget (Runs above). Δ and p: Mamba minus "
             "UNet on the same episodes, for the seeds both backbones have.", "",
             "| task | mamba | unet | setting | protocol | mamba success | p50 ms | unet success |"
             " p50 ms | unet ms / mamba ms | Δ mamba − unet | McNemar p |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    matches = [{"protocol": "top5"}] + [{"protocol": "final", "setting": s}
                                        for s in VERSUS_SETTINGS]  # fmt: skip
    header = len(lines)
    for task in dict.fromkeys(c["task"] for c in cells):
        rows = _select(cells, task=task, horizon=8)
        variants = {b: dict.fromkeys(c["variant"] for c in rows if c["backbone"] == b)
                    for b in ("mamba", "unet")}  # fmt: skip
        for mamba, unet, match in itertools.product(variants["mamba"], variants["unet"], matches):
            a = _select(rows, variant=mamba, **match)
            b = _select(rows, variant=unet, **match)
            if not a or not b:
                continue
            ms_a, ms_b = _mean_ms(a), _mean_ms(b)
            ratio = "–" if ms_a is None or ms_b is None else f"{ms_b / ms_a:.1f}×"
            final = match["protocol"] == "final"
            delta, p = _p(pooled_pair(a, b)) if final else ("–", "–")
            lines.append(f"| {task} | {mamba} | {unet} | {a[0]['setting']} | "
                         f"{match['protocol']} | {_pct(a)} | {_ms(a)} | {_pct(b)} | {_ms(b)} | "
                         f"{ratio} | {delta} | {p} |")  # fmt: skip
    return lines if len(lines) > header else []


def _pairs(cells) -> list[str]:
    lines = ["", "## Every run: settings against their controls (final protocol)"]
    final = _select(cells, protocol="final")
    for run in dict.fromkeys(c["run"] for c in final):
        rows = _select(final, run=run)
        by_name = {c["setting"]: c for c in rows}
        fewest = fewest_steps_within_ci(rows)
        lines += ["", f"### {run}", ""]
        if fewest:
            text = ", ".join(f"{k} {'–' if v is None else v}" for k, v in fewest.items())
            lines += [f"Fewest DDIM steps within cold-10's 95% CI: {text}.", ""]
        lines += ["| setting | success | 95% CI | Δ vs control | McNemar p | p50 ms |",
                  "|---|---|---|---|---|---|"]  # fmt: skip
        for c in rows:
            control = by_name.get(c.get("control") or Setting(**setting_fields(c)).control)
            pair = paired(c, control) if control is not None and control is not c else None
            delta, p = _p(pair)
            if pair is not None:
                delta = f"{delta} vs {control['setting']}"
                if pair["n"] < max(c["episodes"], control["episodes"]):
                    delta += f" (first {pair['n']} episodes)"
            lines.append(f"| {c['setting']} | {c['successes']}/{c['episodes']} | "
                         f"{c['ci95'][0]:.0%}–{c['ci95'][1]:.0%} | {delta} | {p} | "
                         f"{_ms([c])} |")  # fmt: skip
    return lines


def _probe(cells) -> list[str]:
    rows = _select(cells, protocol="probe")
    if not rows:
        return []
    lines = ["", "## Open-loop probe (held-out demonstrations, normalized actions)", "",
             "| run | setting | windows | mse | mse executed | prior mse | prior shift |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for c in rows:
        lines.append(f"| {c['run']} | {c['setting']} | {c.get('windows')} | {c['mse']:.4f} | "
                     f"{c['mse_executed']:.4f} | {c['prior_mse']:.4f} | "
                     f"{c['prior_shift']:.4f} |")  # fmt: skip
    return lines


def _failures(cells) -> list[str]:
    rows = [c for c in cells if c.get("error")]
    if not rows:
        return []
    lines = [
        "",
        "## Failed cells (rerun the bench to retry them)",
        "",
        "| task | variant | seed | setting | protocol | error |",
        "|---|---|---|---|---|---|",
    ]
    for c in rows:
        error = str(c["error"]).replace("|", "/").replace("\n", " ")[:300]
        lines.append(f"| {c['task']} | {c['variant']} | {c['seed']} | {c['setting']} | "
                     f"{c['protocol']} | {error} |")  # fmt: skip
    return lines
