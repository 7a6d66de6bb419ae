"""`fastdp bench`: the spec and its errors, the aggregation math against hand computations, a
tiny bench end to end (bench.json, tables.md, plots, a failed cell recorded, resume), the local
process pool and the Ray backend."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import pytest
import tomllib
from helpers import run_cli

from fastdp.bench import stats
from fastdp.bench.cells import describe_cpu, top5_cell
from fastdp.bench.outputs import curve_from_cells
from fastdp.bench.runner import plan, run_bench
from fastdp.bench.settings import DEFAULT_START, parse_setting, training_setting
from fastdp.bench.spec import load_spec, preset_names, spec_from_dict
from fastdp.errors import FastDPError
from fastdp.rollout.stats import mcnemar_exact

# A tiny model, two 30-step demos, one epoch, 2-episode evaluations of 20 steps: the machinery,
# not a result. The "broken" variant cannot be built (a 3-level UNet needs T_p divisible by 4):
# its training fails, and the bench must record that and go on.
TINY_SPEC = """
name = "tiny"
tasks = ["metaworld/drawer-close"]
seeds = [0]
settings = ["cold-2", "warm-history-2", "warm-plan-1", "cold-2/ta1"]
protocols = ["top5", "final", "probe"]
[data]
episodes = 2
num_points = 64
max_episode_steps = 30
keep_failures = true
[budget]
epochs = 1
[train]
batch_size = 16
eval_every = 1
eval_episodes = 1
checkpoint_every = 1
threads = 1
lr_warmup_steps = 1
[eval]
episodes = 2
episodes_per_setting = { "warm-plan-1" = 3 }
max_episode_steps = 20
[probe]
episodes = 1
windows = 8
[[variants]]
name = "tiny"
horizon = 8
[variants.policy]
n_layers = 1
hidden_dim = 32
diffusion_step_embed_dim = 32
encoder_channels = [16, 32]
encoder_out_dim = 16
state_mlp_dims = [16, 16]
d_state = 4
[[variants]]
name = "broken"
backbone = "unet"
horizon = 6
settings = ["cold-2"]
"""
CELL_FIELDS = {"task", "backbone", "seed", "setting", "protocol", "episodes", "successes", "ci95",
               "latency_p50_ms", "variant", "config", "budget", "recipe", "key"}  # fmt: skip


# --------------------------------------------------------------------------- the math


def test_mean_std_is_the_population_std_over_seeds():
    assert stats.mean_std([0.8, 0.9]) == pytest.approx((0.85, 0.05, 2))
    assert stats.mean_std([1.0]) == (1.0, 0.0, 1)
    assert stats.mean_std([]) is None


def test_top5_pools_the_best_five_evaluations(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    config = {"policy": {"warmup": True, "warmup_steps": 5}, "train": {"eval_episodes": 20,
              "eval_seed": 100000}}  # fmt: skip
    (run / "config.json").write_text(json.dumps(config))
    rates = [0.0, 0.5, 0.7, 0.9, 0.95, 0.95, 1.0]
    lines = [{"epoch": e, "loss": 1.0} for e in range(1, 15)]
    lines += [{"epoch": 2 * i + 2, "loss": 1.0, "success_rate": r} for i, r in enumerate(rates)]
    (run / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    cell = top5_cell(run)
    # best five: 1.0, .95, .95, .9, .7 -> mean .9; 20 + 19 + 19 + 18 + 14 = 90 of 100 episodes
    assert cell["success_rate"] == pytest.approx(0.9)
    assert (cell["successes"], cell["episodes"]) == (90, 100)
    assert cell["setting"] == "warm-history-5" and len(cell["evaluations"]) == 7
    assert len(cell["losses"]) == 21 and cell["losses"][0] == [1, 1.0]
    # the training curve survives the run directory (runs/ is not committed)
    curve = curve_from_cells([{**cell, "run": "r"}], "r")
    assert [r["loss"] for r in curve if "loss" in r] == [1.0] * 21
    assert [r["success_rate"] for r in curve if "success_rate" in r] == rates
    # Wilson 95% for 90/100 by hand: center (0.9 + z²/200) / (1 + z²/100), half-width
    # z sqrt(0.9 * 0.1 / 100 + z²/40000) / (1 + z²/100)
    z2 = 1.959963984540054**2
    center = (0.9 + z2 / 200) / (1 + z2 / 100)
    half = math.sqrt(z2) * math.sqrt(0.0009 + z2 / 40000) / (1 + z2 / 100)
    assert cell["ci95"] == pytest.approx([center - half, center + half])
    assert cell["ci95"] == pytest.approx([0.8256, 0.9448], abs=1e-4)


def test_the_machine_note_tells_cpu_generations_apart():
    """Two VMs that both say "AMD EPYC" (a Zen 2 and a Zen 5 here) train to different floats:
    the note names family, model and vector width, from the first processor's block only."""
    zen2 = (
        "processor\t: 0\nmodel name\t: AMD EPYC\ncpu family\t: 23\nmodel\t\t: 49\n"
        "flags\t\t: fpu avx2 fma\n"
    )
    zen5 = zen2.replace("23", "26").replace("49", "2").replace("avx2 fma", "avx2 avx512f fma")
    assert describe_cpu(zen2) == "AMD EPYC (family 23 model 49, avx2)"
    assert describe_cpu(zen5 + "\nprocessor\t: 1\nmodel name\t: other\n") == (
        "AMD EPYC (family 26 model 2, avx512)"
    )
    assert describe_cpu("model name\t: Some ARM\n") == "Some ARM"
    assert describe_cpu("processor\t: 0\n") == ""


def test_mcnemar_and_the_pooled_pair_by_hand():
    first = [True, True, True, True, False, False]
    second = [False, False, False, True, False, True]
    # discordant 3 vs 1: p = 2 * P(Bin(4, 1/2) <= 1) = 2 * 5/16
    assert mcnemar_exact(first, second)["p_value"] == pytest.approx(10 / 16)
    pair = stats.paired({"outcomes": first}, {"outcomes": second})
    assert pair["delta"] == pytest.approx(2 / 6)
    cells = [{"seed": 0, "outcomes": first}, {"seed": 1, "outcomes": [True, True]}]
    controls = [{"seed": 0, "outcomes": second}, {"seed": 1, "outcomes": [False, False]}]
    pooled = stats.pooled_pair(cells, controls)
    # 8 pairs: 5 first-only, 1 second-only -> 2 * (1 + 6) / 64
    assert pooled["n"] == 8 and pooled["p_value"] == pytest.approx(14 / 64)
    assert pooled["delta"] == pytest.approx((6 - 2) / 8)
    # a 4-episode cell pairs with the first 4 episodes of a 6-episode control of the same
    # eval seed (the same env seeds and noise); another eval seed does not pair
    short = {"outcomes": first[:4], "eval_seed": 0}
    pair = stats.paired(short, {"outcomes": second, "eval_seed": 0})
    assert pair["n"] == 4 and pair["delta"] == pytest.approx((4 - 1) / 4)
    assert stats.paired(short, {"outcomes": second, "eval_seed": 50}) is None
    pooled = stats.pooled_pair([{**short, "seed": 0}], [{"outcomes": second, "eval_seed": 0,
                                                          "seed": 0}])  # fmt: skip
    assert pooled["n"] == 4


def test_fewest_steps_within_cold10_ci():
    def cell(name, rate):
        s = parse_setting(name)
        return {"setting": name, "success_rate": rate, "ci95": [rate - 0.1, rate + 0.1],
                "warm": s.warm, "steps": s.steps, "prior": s.prior, "start": s.start,
                "action_steps": s.action_steps}  # fmt: skip

    cells = [cell("cold-10", 0.9), cell("cold-5", 0.85), cell("cold-3", 0.5),
             cell("warm-history-5", 0.9), cell("warm-history-3", 0.8),
             cell("cold-3/ta1", 0.9)]  # fmt: skip
    assert stats.fewest_steps_within_ci(cells) == {"cold": 5, "history": 3}  # /ta1: another T_a


def test_tables_put_the_default_start_beside_the_papers_warm_up():
    from fastdp.bench.tables import render_tables

    def cell(setting, protocol, outcomes):
        parsed = parse_setting(setting)
        return {"task": "metaworld/disassemble", "variant": "fastdp", "backbone": "mamba",
                "horizon": 8, "seed": 0, "run": "r", "setting": setting, "protocol": protocol,
                "warm": parsed.warm, "steps": parsed.steps, "prior": parsed.prior,
                "start": parsed.start, "outcomes": outcomes, "episodes": len(outcomes),
                "successes": sum(outcomes), "success_rate": sum(outcomes) / len(outcomes),
                "ci95": [0.0, 1.0], "latency_p50_ms": 5.0}  # fmt: skip

    cells = [
        cell(DEFAULT_START, "top5", [1, 1, 1, 0]),  # top5 is the training setting's
        cell(DEFAULT_START, "final", [1] * 8 + [0, 0]),
        cell("cold-5", "final", [1] * 4 + [0] * 6),
        cell("warm-history-5", "final", [1] * 5 + [0] * 5),
        cell("cold-10", "final", [1] * 6 + [0] * 4),
    ]
    tables = render_tables(cells)
    table4 = tables.split("## Table 4")[1].split("## Table 5")[0]
    default_row = next(line for line in table4.splitlines() if f"| {DEFAULT_START} |" in line)
    # the paper's FastDP w/ warm-up (85 ± 9), our top5 (75) and final (80) of the default start
    assert "| 85 ± 9 | 75 ± 0 (n=1) | 80 ± 0 (n=1) | 10 |" in default_row
    table5 = tables.split("## Table 5")[1].split("## Table 6")[0]
    row5 = next(line for line in table5.splitlines() if "| fastdp | 5 |" in line)
    # warm-history-5 50 vs cold-5 40 (+10%), the default 80 vs cold-5 40 (+40%)
    assert "| 50 ± 0 (n=1) | 40 ± 0 (n=1) | +10% |" in row5
    assert "| 80 ± 0 (n=1) | +40% |" in row5


def test_runs_table_counts_the_evaluations_top5_picked_from():
    from fastdp.bench.tables import render_tables

    trained = {"epochs": 195, "steps": 1560, "time_s": 2618.0, "stopped": None}
    base = {"task": "adroit/pen", "variant": "unet-small", "backbone": "unet", "horizon": 8,
            "seed": 0, "run": "pen__unet-small__s0", "setting": "cold-10", "warm": False,
            "steps": 10, "prior": "history", "start": "matched", "outcomes": [1, 0],
            "episodes": 2, "successes": 1, "success_rate": 0.5, "ci95": [0.0, 1.0],
            "latency_p50_ms": 300.0, "recipe": {"trained": trained}}  # fmt: skip
    evaluations = [{"epoch": e, "success_rate": r} for e, r in ((40, 0.0), (80, 0.45),
                   (120, 0.5), (160, 0.5), (195, 0.5))]  # fmt: skip
    top5 = {**base, "protocol": "top5", "evaluations": evaluations, "success_rate": 0.39}
    runs = render_tables([top5, {**base, "protocol": "final"}]).split("## Runs")[1]
    row = next(line for line in runs.splitlines() if "pen__unet-small__s0" in line)
    assert "| 195 | 1560 | 43.6 | 5 |" in row  # five evaluations: top5 is the mean of all
    without = render_tables([{**base, "protocol": "final"}]).split("## Runs")[1]
    assert "| 43.6 | – |" in next(line for line in without.splitlines() if "pen__" in line)


def test_tables_name_each_machine_when_a_resumed_bench_used_two():
    from fastdp.bench.tables import render_tables

    base = {"task": "adroit/door", "variant": "a", "backbone": "mamba", "horizon": 8,
            "seed": 0, "run": "door__a__s0", "setting": "cold-10", "warm": False, "steps": 10,
            "prior": "history", "start": "matched", "outcomes": [1, 0], "episodes": 2,
            "successes": 1, "success_rate": 0.5, "ci95": [0.0, 1.0], "latency_p50_ms": 30.0,
            "protocol": "final", "machine": "Zen 2"}  # fmt: skip
    other = {**base, "variant": "b", "run": "door__b__s0", "machine": "Zen 5"}
    tables = render_tables([base, {**base, "setting": "cold-5", "steps": 5}, other])
    note = next(line for line in tables.splitlines() if line.startswith("Cells measured on"))
    assert "Zen 2: door__a__s0; Zen 5: door__b__s0." in note
    assert "Cells measured on" not in render_tables([base, {**other, "machine": "Zen 2"}])


def test_tables_put_fastdp_and_the_unet_side_by_side():
    from fastdp.bench.tables import render_tables

    def cell(variant, backbone, seed, setting, outcomes, ms):
        parsed = parse_setting(setting)
        return {"task": "metaworld/assembly", "variant": variant, "backbone": backbone,
                "horizon": 8, "seed": seed, "run": f"{variant}{seed}", "setting": setting,
                "protocol": "final", "warm": parsed.warm, "steps": parsed.steps,
                "prior": parsed.prior, "start": parsed.start, "outcomes": outcomes,
                "episodes": len(outcomes), "successes": sum(outcomes), "eval_seed": 0,
                "success_rate": sum(outcomes) / len(outcomes), "ci95": [0.0, 1.0],
                "latency_p50_ms": ms}  # fmt: skip

    cells = [
        cell("fastdp", "mamba", 0, "cold-10", [1] * 9 + [0], 40.0),
        cell("fastdp", "mamba", 1, "cold-10", [1] * 7 + [0] * 3, 50.0),
        cell("unet-small", "unet", 0, "cold-10", [1] * 5 + [0] * 5, 450.0),
        cell("fastdp", "mamba", 0, "cold-5", [1] * 10, 25.0),  # no UNet cold-5: no row
    ]
    section = render_tables(cells).split("## FastDP (Mamba) vs UNet")[1].split("## Every run")[0]
    rows = [line for line in section.splitlines() if line.startswith("| metaworld/")]
    # mamba: seeds 0 and 1 (90%, 70%) -> 80 ± 10, 45 ms; unet seed 0: 50%, 450 ms (10x);
    # paired on seed 0 only: 9 vs 5 of the same 10 episodes, +40%
    assert rows == [
        "| metaworld/assembly | fastdp | unet-small | cold-10 | final | 80 ± 10 (n=2) | 45.0 | "
        "50 ± 0 (n=1) | 450.0 | 10.0× | +40% | 0.12 |"
    ]
    assert "## FastDP (Mamba) vs UNet" not in render_tables(cells[:2])


def test_setting_grammar_and_training_setting():
    warm = parse_setting("warm-plan-3@0.4")
    assert (warm.warm, warm.steps, warm.prior, warm.start, warm.control) == (
        True, 3, "plan", "0.4", "cold-3")  # fmt: skip
    assert parse_setting("cold-5").control == "cold-10"
    assert not warm.forward and parse_setting("warm-history-5~0.5").forward
    replan = parse_setting("warm-history-5~0.3/ta2")
    assert (replan.action_steps, replan.steps, replan.start, replan.forward) == (2, 5, "0.3", True)
    assert replan.control == "warm-history-5~0.3" and parse_setting("cold-10/ta1").control == (
        "cold-10")  # fmt: skip
    assert parse_setting("cold-5").action_steps is None


def test_forward_process_start_matches_the_noise_to_the_start_timestep():
    import math

    from fastdp.bench.settings import chunk_policy
    from fastdp.policy import FastDPPolicy
    from fastdp.policy.config import PolicyConfig

    policy = FastDPPolicy(PolicyConfig(n_layers=1, hidden_dim=16), normalizer=None)
    runner = chunk_policy(policy, parse_setting("warm-history-5~0.5"), "cpu").policy
    k = runner.warmup_start_timestep
    abar = float(runner.scheduler._abar[k])
    assert k == 50 and runner.warmup_noise_std == pytest.approx(math.sqrt((1 - abar) / abar))
    same_noise = chunk_policy(policy, parse_setting("warm-history-5@0.5"), "cpu").policy
    assert same_noise.warmup_noise_std == 0.1  # @: the paper's small noise
    paper = chunk_policy(policy, parse_setting("warm-history-5"), "cpu").policy
    assert (paper.warmup_start_timestep, paper.warmup_noise_std) == (5, 0.1)


def test_setting_grammar_rejects():
    with pytest.raises(FastDPError, match="unknown setting 'warm-5'"):
        parse_setting("warm-5")
    with pytest.raises(FastDPError, match="'cold-10/ta0': at least 1 action per chunk"):
        parse_setting("cold-10/ta0")
    too_many = 'tasks = ["metaworld/reach"]\nsettings = ["cold-10/ta9"]\n'
    refusal = "'cold-10/ta9': actions per chunk must be 1 to T_p=8, not 9"
    with pytest.raises(FastDPError, match=refusal):
        spec_from_dict(tomllib.loads(too_many))  # the default T_p is 8
    assert training_setting({"warmup": True, "warmup_steps": 5}) == "warm-history-5"
    from fastdp.policy.config import PolicyConfig

    assert training_setting(PolicyConfig().to_dict()) == DEFAULT_START == "warm-history-5~0.3"
    assert training_setting({"warmup": False, "num_inference_steps": 10}) == "cold-10"


# --------------------------------------------------------------------------- the spec


def test_presets_load_and_say_what_the_issue_asks():
    assert {"smoke", "paper-metaworld", "paper-horizon"} <= set(preset_names())
    spec = load_spec(preset="paper-metaworld")
    # Disassemble first (furthest from the paper), Assembly (the easiest) last
    assert spec.tasks == ("metaworld/disassemble", "metaworld/stick-push", "metaworld/assembly")
    fastdp, unet = spec.variants
    assert spec.seeds_of(fastdp) == (0, 1) and spec.seeds_of(unet) == (0,)
    assert unet.policy_fields()["unet_down_dims"] == [184, 368, 736]
    assert spec.eval.episodes_for("cold-10") == 100 and spec.eval.episodes_for("cold-3") == 50
    # both priors of the paper's start at 5 and 3 steps, each paired with its cold-N
    for prior in ("history", "plan"):
        assert {f"warm-{prior}-5", f"warm-{prior}-3"} <= set(spec.settings)
    assert spec.train_config(fastdp, 1).max_minutes == spec.train_config(unet, 0).max_minutes
    horizons = [v.policy["horizon"] for v in load_spec(preset="paper-horizon").variants]
    assert horizons == [8, 16, 32]
    smoke = load_spec(preset="smoke", overrides=["eval.episodes=3", "budget.epochs=1"])
    assert (smoke.eval.episodes, smoke.budget.epochs) == (3, 1)
    adroit = load_spec(preset="paper-adroit")
    assert adroit.tasks == ("adroit/hammer", "adroit/door", "adroit/pen")
    assert "warm-history-5~0.3" in adroit.settings and adroit.data.max_attempts == 40
    demos = load_spec(preset="cpu-demos")
    assert demos.data.episodes == 40 and demos.budget.budget_minutes == 20
    assert [demos.train_config(v, 0).max_train_episodes for v in demos.variants] == [10, 40, 20]


def test_bench_help_names_every_shipped_preset(monkeypatch, capsys):
    monkeypatch.setenv("COLUMNS", "200")
    code, out, _ = run_cli(monkeypatch, capsys, "bench", "--help")
    assert code == 0
    assert all(name in out for name in preset_names())


def test_expert_config_reaches_collect_and_is_checked_per_task():
    text = 'tasks = ["adroit/door"]\n[data]\nexpert_config = { samples = 8, horizon = 6 }\n'
    spec = spec_from_dict(tomllib.loads(text))
    jobs = [j for j in plan(spec, Path("/nowhere")) if j.kind == "collect"]
    assert jobs[0].args["data"]["expert_config"] == {"samples": 8, "horizon": 6}
    with pytest.raises(FastDPError, match="expert_config, adroit/door: .*samples"):
        spec_from_dict(tomllib.loads(text.replace("samples = 8", "samples = 1")))
    scripted = 'tasks = ["metaworld/reach"]\n[data]\nexpert_config = { samples = 8 }\n'
    with pytest.raises(FastDPError, match="takes no expert settings"):
        spec_from_dict(tomllib.loads(scripted))


def test_action_noise_reaches_collect_and_is_checked():
    text = 'tasks = ["metaworld/reach"]\n[data]\naction_noise = 0.1\n'
    jobs = plan(spec_from_dict(tomllib.loads(text)), Path("/nowhere"))
    assert jobs[0].kind == "collect" and jobs[0].args["data"]["action_noise"] == 0.1
    with pytest.raises(FastDPError, match=r"action_noise must be in \[0, 1\], got 1.5"):
        spec_from_dict(tomllib.loads(text.replace("0.1", "1.5")))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('tasks = ["metaworld/drawer-close"]\nbogus = 1', "unknown key 'bogus'"),
        ('tasks = ["metaworld/drawer-clos"]', "drawer-close"),
        ('tasks = ["metaworld/reach"]\nsettings = ["warm-9"]', "unknown setting 'warm-9'"),
        ('tasks = ["metaworld/reach"]\n[eval]\nepisode = 3', "unknown key 'episode' in"),
        (
            'tasks = ["metaworld/reach"]\n[[variants]]\nname = "a"\npolicy = {horizn = 8}',
            "unknown policy key 'horizn'",
        ),  # fmt: skip
        ('tasks = ["metaworld/reach"]\n[train]\nlr = -1', "lr > 0"),
        ('tasks = ["metaworld/reach"]\n[eval]\nepisodes = "x"', "episodes must be int, got 'x'"),
        ("tasks = [", "not valid TOML"),
    ],
)
def test_spec_mistakes_are_one_line_exit_2(tmp_path, monkeypatch, capsys, text, message):
    spec = tmp_path / "spec.toml"
    spec.write_text(text)
    code, _out, err = run_cli(monkeypatch, capsys, "bench", spec, "--out", tmp_path / "b")
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "b").exists()


def test_unknown_preset_and_missing_out(tmp_path, monkeypatch, capsys):
    code, _, err = run_cli(monkeypatch, capsys, "bench", "--preset", "nope", "--out", tmp_path)
    assert code == 2 and "unknown preset 'nope'" in err
    code, _, err = run_cli(monkeypatch, capsys, "bench", "--preset", "smoke")
    assert code == 2 and "--out DIR" in err


def test_dry_run_lists_the_jobs(tmp_path, monkeypatch, capsys):
    code, out, _ = run_cli(monkeypatch, capsys, "bench", "--preset", "paper-metaworld", "--out",
                           tmp_path / "b", "--dry-run")  # fmt: skip
    # 3 tasks x (2 fastdp seeds + 1 unet) runs x (12 settings + top5)
    assert code == 0 and "117 cells" in out and "train:stick-push__unet-small__s0" in out
    assert not (tmp_path / "b").exists()


def test_only_selects_runs_and_the_collections_they_need(tmp_path, monkeypatch, capsys):
    from fastdp.bench.runner import select_runs

    spec = load_spec(None, "paper-metaworld", [])
    jobs = select_runs(plan(spec, tmp_path), ["assembly__fastdp__s1"])
    assert [j.key for j in jobs][:2] == ["collect:metaworld/assembly", "train:assembly__fastdp__s1"]
    assert len(jobs) == 2 + 12 and all("assembly__fastdp__s1" in j.key for j in jobs[1:])
    assert len(select_runs(plan(spec, tmp_path), ["*unet*"])) == 3 + 3 * 13
    code, out, _ = run_cli(monkeypatch, capsys, "bench", "--preset", "paper-metaworld", "--out",
                           tmp_path / "b", "--dry-run", "--only", "*__s1")  # fmt: skip
    assert code == 0 and "39 cells" in out and "assembly__fastdp__s0" not in out
    code, _, err = run_cli(monkeypatch, capsys, "bench", "--preset", "paper-metaworld", "--out",
                           tmp_path / "b", "--only", "assembly__fastdp__s9")  # fmt: skip
    assert code == 2 and "matches no run" in err and "assembly__fastdp__s1" in err, err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "b").exists()


# --------------------------------------------------------------------------- end to end


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """The tiny bench run once through the CLI: (spec path, out dir, bench.json)."""
    root = tmp_path_factory.mktemp("bench")
    spec = root / "tiny.toml"
    spec.write_text(TINY_SPEC)
    out = root / "out"
    mp, cap = pytest.MonkeyPatch(), _Capture()
    code, stdout, _ = run_cli(mp, cap, "bench", spec, "--out", out, "--workers", "1",
                              "--no-progress")  # fmt: skip
    mp.undo()
    assert code == 0, stdout
    return spec, out, json.loads((out / "bench.json").read_text())


class _Capture:
    """capsys for a module-scoped fixture: the CLI prints to the real stdout, nothing to read."""

    def readouterr(self):
        return type("C", (), {"out": "", "err": ""})()


def test_bench_json_has_every_cell_with_the_schema(bench):
    _spec, _out, data = bench
    cells = data["cells"]
    assert data["spec"]["name"] == "tiny" and data["machine"]
    ok = [c for c in cells if not c.get("error")]
    got = sorted((c["setting"], c["protocol"]) for c in ok)
    assert got == sorted([("warm-history-5~0.3", "top5"), ("cold-2", "final"),
                          ("warm-history-2", "final"), ("warm-plan-1", "final"),
                          ("cold-2/ta1", "final"), ("cold-2", "probe"), ("warm-history-2", "probe"),
                          ("warm-plan-1", "probe")])  # fmt: skip
    for cell in ok:
        assert CELL_FIELDS <= set(cell), CELL_FIELDS - set(cell)
        assert cell["variant"] == "tiny" and cell["backbone"] == "mamba"
        assert cell["budget"] == {"epochs": 1, "budget_minutes": None, "max_minutes": None}
        assert cell["recipe"]["trained"]["epochs"] == 1
        kept = cell["recipe"]["demonstrations"]  # which collection attempts the data kept
        assert len(kept["episode_attempts"]) == len(kept["episode_seeds"]) == 2
        assert cell["config"]["policy"]["hidden_dim"] == 32
    final = {c["setting"]: c for c in ok if c["protocol"] == "final"}
    assert final["cold-2"]["episodes"] == 2 and final["warm-plan-1"]["episodes"] == 3
    # /ta1: one action per chunk, so 20 calls per 20-step episode against cold-2's 5
    assert final["cold-2/ta1"]["action_steps"] == 1 and final["cold-2"]["action_steps"] is None
    assert final["cold-2/ta1"]["episode_steps"] == final["cold-2"]["episode_steps"] == [20, 20]
    for cell in final.values():
        assert len(cell["outcomes"]) == cell["episodes"] and cell["latency_p50_ms"] > 0
        assert 0 <= cell["ci95"][0] <= cell["ci95"][1] <= 1
    top5 = next(c for c in ok if c["protocol"] == "top5")
    assert top5["episodes"] == 1 and top5["evaluations"][0]["epoch"] == 1
    probe = {c["setting"]: c for c in ok if c["protocol"] == "probe"}
    assert probe["cold-2"]["prior_shift"] == 0.0  # no prior reaches a cold start
    assert probe["warm-history-2"]["prior_shift"] > 0 and probe["cold-2"]["windows"] == 8


def test_a_failed_training_is_recorded_and_the_rest_goes_on(bench):
    _spec, out, data = bench
    failed = [c for c in data["cells"] if c.get("error")]
    assert {(c["variant"], c["protocol"]) for c in failed} == {
        ("broken", "top5"), ("broken", "final"), ("broken", "probe")}  # fmt: skip
    assert all("divisible by 4" in c["error"] for c in failed)
    tables = (out / "tables.md").read_text()
    assert "## Failed cells" in tables and "divisible by 4" in tables


def test_tables_and_plots(bench):
    _spec, out, _data = bench
    tables = (out / "tables.md").read_text()
    for heading in ("## Table 4 shape", "## Table 5 shape", "## Table 6 shape",
                    "## Every run", "## Open-loop probe"):  # fmt: skip
        assert heading in tables
    assert "| warm-history-2 | " in tables and "vs cold-2" in tables
    assert "| cold-2/ta1 | " in tables
    for name in ("success_vs_steps.png", "success_vs_latency.png", "training.png"):
        assert (out / "plots" / name).stat().st_size > 1000


def test_rerun_does_no_new_work_and_an_interrupted_cell_is_redone(bench, tmp_path):
    spec_path, out, data = bench
    spec = load_spec(spec_path)
    spec = type(spec)(**{**spec.__dict__, "variants": spec.variants[:1]})  # drop "broken"
    run = out / "runs" / "drawer-close__tiny__s0"
    trained = (run / "summary.json").stat().st_mtime_ns
    assert run_bench(spec, out, progress=False)["jobs_run"] == 0
    # a cell lost as if the bench was killed while evaluating it: only that evaluation reruns,
    # on the same checkpoint, episodes and noise
    cells = json.loads((out / "bench.json").read_text())["cells"]
    lost = next(c for c in cells if c["protocol"] == "final" and c["setting"] == "warm-plan-1")
    kept = [c for c in cells if c is not lost]
    (out / "bench.json").write_text(json.dumps({**data, "cells": kept}))
    summary = run_bench(spec, out, progress=False)
    assert summary["new_cells"] == 1  # (its collect and train jobs only find their outputs)
    again = json.loads((out / "bench.json").read_text())["cells"]
    redone = next(c for c in again if c["key"] == lost["key"])
    assert redone["outcomes"] == lost["outcomes"] and len(again) == len(cells)
    assert (run / "summary.json").stat().st_mtime_ns == trained


def test_a_run_trained_again_supersedes_the_cells_of_its_lost_checkpoint(bench, tmp_path):
    """A fresh machine has bench.json but not runs/: a run with cells still to measure is
    trained again, and its old cells (another training) move to `superseded`, not mixed in."""
    import shutil

    spec_path, out, _data = bench
    spec = load_spec(spec_path)
    spec = type(spec)(**{**spec.__dict__, "variants": spec.variants[:1]})
    moved = tmp_path / "out"
    shutil.copytree(out, moved)
    shutil.rmtree(moved / "runs")
    before = json.loads((moved / "bench.json").read_text())["cells"]
    tiny = [c for c in before if c["variant"] == "tiny"]
    lost = next(c for c in tiny if c["protocol"] == "final")
    kept = [c for c in before if c is not lost]  # one cell still to measure
    (moved / "bench.json").write_text(json.dumps({"cells": kept}))
    summary = run_bench(spec, moved, progress=False)
    after = json.loads((moved / "bench.json").read_text())
    assert summary["new_cells"] == len(tiny)  # every cell of the run, measured on the new one
    assert sorted(c["key"] for c in after["superseded"]) == sorted(
        c["key"] for c in tiny if c is not lost)  # fmt: skip
    assert all("trained again" in c["superseded"] for c in after["superseded"])
    new = [c for c in after["cells"] if c["variant"] == "tiny"]
    assert sorted(c["key"] for c in new) == sorted(c["key"] for c in tiny)


def test_only_leaves_a_lost_run_and_its_cells_alone(bench, tmp_path):
    """--only another run: the run whose checkpoint is gone is neither trained again nor are its
    cells superseded, so a lost run's measured cells can be kept."""
    import shutil

    spec_path, out, _data = bench
    moved = tmp_path / "out"
    shutil.copytree(out, moved)
    shutil.rmtree(moved / "runs")
    before = json.loads((moved / "bench.json").read_text())["cells"]
    lost = next(c for c in before if c["variant"] == "tiny" and c["protocol"] == "final")
    (moved / "bench.json").write_text(json.dumps({"cells": [c for c in before if c is not lost]}))
    summary = run_bench(load_spec(spec_path), moved, progress=False, only=["*broken*"])
    after = json.loads((moved / "bench.json").read_text())
    assert summary["jobs_run"] == 5  # collect, held-out collect, train (it fails), final, probe
    assert not after.get("superseded") and not (moved / "runs" / "drawer-close__tiny__s0").exists()
    assert len(after["cells"]) == len(before) - 1


def test_pool_backend_runs_jobs_in_processes(bench):
    from fastdp.bench.backends import PoolBackend
    from fastdp.bench.jobs import Job

    spec_path, out, _data = bench
    backend = PoolBackend(2)
    try:
        data = dataclasses.asdict(load_spec(spec_path).data)  # what the bench collected with
        args = {"task": "metaworld/drawer-close", "data": data}
        job = Job("collect", "c", {**args, "out": str(out / "data" / "drawer-close.zarr")})
        handle = backend.submit(job)
        (done,) = backend.wait([handle])
        assert backend.result(done)["reused"] is True
    finally:
        backend.close()


def test_ray_backend_with_a_local_instance(bench):
    ray = pytest.importorskip("ray")
    from fastdp.bench.backends import RayBackend

    spec_path, out, data = bench
    spec = load_spec(spec_path)
    spec = type(spec)(**{**spec.__dict__, "variants": spec.variants[:1]})
    cells = json.loads((out / "bench.json").read_text())["cells"]
    lost = next(c for c in cells if c["protocol"] == "final" and c["setting"] == "cold-2")
    (out / "bench.json").write_text(json.dumps({**data, "cells": [c for c in cells if c is not
                                                                  lost]}))  # fmt: skip
    try:
        ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    except Exception as exc:  # Ray's node start times out on an overloaded machine
        pytest.skip(f"a local Ray instance did not start: {exc}")
    try:
        summary = run_bench(spec, out, RayBackend(), progress=False)
    finally:
        ray.shutdown()
    assert summary["new_cells"] == 1
    redone = next(c for c in json.loads((out / "bench.json").read_text())["cells"]
                  if c["key"] == lost["key"])  # fmt: skip
    assert redone["outcomes"] == lost["outcomes"]


def test_ray_missing_is_one_clear_error(monkeypatch):
    import builtins

    from fastdp.bench.backends import RayBackend

    real_import = builtins.__import__

    def no_ray(name, *args, **kwargs):
        if name == "ray":
            raise ImportError("no ray")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    with pytest.raises(FastDPError, match=r"pip install 'fastdp\[ray\]'"):
        RayBackend()


def test_spec_of_a_path_must_exist(tmp_path):
    with pytest.raises(FastDPError, match="no spec file"):
        load_spec(Path(tmp_path / "none.toml"))


def test_a_collection_short_of_episodes_says_what_to_set_in_the_bench(tmp_path):
    from fastdp.bench.jobs import collect_job

    # 12 steps are too few for the reach expert to succeed: every attempt fails
    data = {"episodes": 1, "max_attempts": 1, "max_episode_steps": 12, "num_points": 64}
    with pytest.raises(FastDPError, match=r"only 0 of 1 .* --set data.max_attempts=N"):
        collect_job("metaworld/reach", str(tmp_path / "reach.zarr"), {**data, "workers": 1})


def test_a_dataset_of_other_settings_is_not_reused(tmp_path):
    from fastdp.bench.jobs import collect_job
    from fastdp.data import ReplayBuffer

    pytest.importorskip("gymnasium_robotics", reason="the adroit extra is not installed")
    out = tmp_path / "hammer.zarr"
    planner = {"samples": 4, "horizon": 2, "knots": 2}
    data = {"episodes": 1, "workers": 1, "keep_failures": True, "max_episode_steps": 2}
    data = {**data, "num_points": 64, "expert_config": planner}
    assert not collect_job("adroit/hammer", str(out), data)["reused"]
    # a changed planner (or planner default), a changed cloud: collect's resume check names it
    other_expert = {**data, "expert_config": {**planner, "horizon": 3}}
    with pytest.raises(FastDPError, match=r"collected with expert_config=.*'horizon': 2.*data\.\*"):
        collect_job("adroit/hammer", str(out), other_expert)
    with pytest.raises(FastDPError, match=r"collected with num_points=64.* aside"):
        collect_job("adroit/hammer", str(out), {**data, "num_points": 128})
    # recorded before a planner knob existed: read with the knob's class default (off)
    buffer = ReplayBuffer.open(out, mode="a")
    older = {k: v for k, v in buffer.attrs["expert_config"].items() if k != "smoothness"}
    buffer.update_attrs({"expert_config": older})
    reused = collect_job("adroit/hammer", str(out), data)
    assert reused["reused"] and ReplayBuffer.open(out).n_episodes == 1
