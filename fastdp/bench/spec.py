"""The bench spec: a TOML file (or a preset under `presets/`) read into frozen dataclasses.

    name = "smoke"
    tasks = ["metaworld/drawer-close"]
    seeds = [0]                       # training seeds (each variant may give its own)
    settings = ["cold-10", "warm-history-5"]
    protocols = ["top5", "final"]     # and "probe" (open loop)
    [data]    episodes, num_points, seed, workers, max_episode_steps, keep_failures,
              max_attempts, expert_config = {KEY = VALUE} (Adroit's MPC planner, every task),
              action_noise (DART: noise on the executed actions, see fastdp.envs.noise)
    [budget]  epochs, budget_minutes, max_minutes   # per run (a variant's [train] may override)
    [train]   any TrainConfig field, for every run (eval_every, batch_size, threads, ...)
    [eval]    episodes, episodes_per_setting, seed, workers, threads, max_episode_steps, device
    [probe]   episodes, seed, windows
    [[variants]]  name, backbone, unet_preset, horizon, condition_on_prior, prediction_type,
                  policy = {PolicyConfig fields}, train = {TrainConfig fields}, seeds, settings

Every mistake (unknown key, task or setting, a value a config rejects) is one FastDPError line.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from fastdp.bench.settings import check_action_steps, parse_setting
from fastdp.errors import FastDPError

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser as a package
    import tomli as tomllib

PROTOCOLS = ("top5", "final", "probe")
VARIANT_SHORTCUTS = ("horizon", "condition_on_prior", "prediction_type")  # PolicyConfig fields
NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
# what every bench run trains with unless the spec says otherwise: evaluations during training
# for the top5 protocol (DP3: 20 episodes at regular intervals)
TRAIN_DEFAULTS = {"eval_every": 25, "eval_episodes": 20, "checkpoint_every": 25}


@dataclass(frozen=True)
class DataSpec:
    """Expert demonstrations per task, collected once into DIR/data/<task>.zarr."""

    episodes: int = 10
    num_points: int = 512
    seed: int = 0
    workers: int = 1
    max_episode_steps: int | None = None
    keep_failures: bool = False
    max_attempts: int | None = None  # default: 3 x episodes (fastdp collect's)
    expert_config: dict = field(default_factory=dict)  # planner settings; {}: each task's own
    action_noise: float = 0.0  # std of the noise on executed expert actions (DART); 0: none


@dataclass(frozen=True)
class BudgetSpec:
    """The training budget of every run: epochs (the LR schedule's plan) and/or minutes."""

    epochs: int = 3000
    budget_minutes: float | None = None  # plan the run to this time (train --budget-minutes)
    max_minutes: float | None = None


@dataclass(frozen=True)
class EvalSpec:
    """The `final` protocol: closed-loop episodes of the final EMA checkpoint per setting."""

    episodes: int = 50
    episodes_per_setting: dict = field(default_factory=dict)  # setting -> episodes
    seed: int = 0  # env seeds seed .. seed + episodes - 1, the same for every setting
    workers: int = 1  # env processes per evaluation
    threads: int = 1  # torch threads per evaluation
    max_episode_steps: int | None = None
    device: str = "cpu"

    def episodes_for(self, setting: str) -> int:
        return int(self.episodes_per_setting.get(setting, self.episodes))


@dataclass(frozen=True)
class ProbeSpec:
    """The open-loop probe: windows of held-out demonstrations (collected with `seed`)."""

    episodes: int = 3
    seed: int = 1_000_000
    windows: int = 256


@dataclass(frozen=True)
class Variant:
    """One training config: a backbone and overrides of PolicyConfig / TrainConfig."""

    name: str
    backbone: str = "mamba"
    unet_preset: str | None = None  # small | full (unet only)
    policy: dict = field(default_factory=dict)
    train: dict = field(default_factory=dict)
    seeds: tuple[int, ...] | None = None
    settings: tuple[str, ...] | None = None

    def policy_fields(self) -> dict:
        """The PolicyConfig fields this variant sets (the shapes come from the dataset)."""
        from fastdp.policy.config import UNET_SMALL_DOWN_DIMS, PolicyConfig

        fields = {"backbone": self.backbone, **self.policy}
        if self.unet_preset is not None:
            small = self.unet_preset == "small"
            fields["unet_down_dims"] = list(
                UNET_SMALL_DOWN_DIMS if small else PolicyConfig().unet_down_dims
            )
        return fields


@dataclass(frozen=True)
class BenchSpec:
    name: str
    tasks: tuple[str, ...]
    variants: tuple[Variant, ...]
    seeds: tuple[int, ...] = (0,)
    settings: tuple[str, ...] = ("cold-10",)
    protocols: tuple[str, ...] = ("top5", "final")
    description: str = ""
    data: DataSpec = DataSpec()
    budget: BudgetSpec = BudgetSpec()
    train: dict = field(default_factory=dict)
    eval: EvalSpec = EvalSpec()
    probe: ProbeSpec = ProbeSpec()

    def seeds_of(self, variant: Variant) -> tuple[int, ...]:
        return variant.seeds if variant.seeds is not None else self.seeds

    def settings_of(self, variant: Variant) -> tuple[str, ...]:
        return variant.settings if variant.settings is not None else self.settings

    def train_config(self, variant: Variant, seed: int):
        """The TrainConfig of one run: bench defaults, budget, [train], the variant's, seed."""
        from fastdp.training import TrainConfig

        values = {**TRAIN_DEFAULTS, **dataclasses.asdict(self.budget), **self.train}
        values.update({**variant.train, "seed": seed})
        return TrainConfig.from_dict(values)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def preset_names() -> list[str]:
    folder = resources.files("fastdp.bench") / "presets"
    return sorted(
        p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml")
    )


def preset_text(name: str) -> str:
    path = resources.files("fastdp.bench") / "presets" / f"{name}.toml"
    if not path.is_file():
        raise FastDPError(f"unknown preset {name!r}; presets: {', '.join(preset_names())}")
    return path.read_text()


def load_spec(path: str | Path | None = None, preset: str | None = None, overrides=()) -> BenchSpec:
    """The spec in TOML file `path` or preset `preset`, with `KEY=VALUE` overrides applied
    (dotted keys, TOML values: `eval.episodes=3`, `tasks=["metaworld/reach"]`)."""
    if (path is None) == (preset is None):
        raise FastDPError("give a spec file or --preset NAME (one of them)")
    source = f"preset {preset}" if preset else str(path)
    if preset:
        text = preset_text(preset)
    else:
        if not Path(path).is_file():
            raise FastDPError(f"no spec file at {path}")
        text = Path(path).read_text()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise FastDPError(f"{source} is not valid TOML: {exc}") from exc
    for item in overrides:
        _apply_override(data, item)
    return spec_from_dict(data, source)


def _apply_override(data: dict, item: str) -> None:
    key, sep, value = item.partition("=")
    if not sep or not key.strip():
        raise FastDPError(f"--set needs KEY=VALUE, got {item!r}")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()  # a bare word: a string
    *parents, last = key.strip().split(".")
    node = data
    for part in parents:
        if part == "variants" or isinstance(node.get(part), list):
            raise FastDPError(f"--set cannot reach into a list ({key}); edit the spec file")
        node = node.setdefault(part, {})
    node[last] = parsed


def _section(cls, data, where: str):
    """An instance of dataclass `cls` from TOML table `data`; unknown keys are one clear line."""
    if not isinstance(data, dict):
        raise FastDPError(f"{where} must be a table, got {type(data).__name__}")
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise FastDPError(f"unknown key {unknown[0]!r} in {where}; known: {', '.join(known)}")
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    _check_scalar_types(cls, values, where)
    try:
        return cls(**values)
    except TypeError as exc:
        raise FastDPError(f"{where}: {exc}") from exc


_SCALARS = {"int": (int,), "float": (int, float), "bool": (bool,), "str": (str,)}


def _check_scalar_types(cls, values: dict, where: str) -> None:
    """One clear line for a scalar field given a value of another type (`episodes = "x"`);
    fields of other types (tuples, tables) are checked where they are used."""
    for f in dataclasses.fields(cls):
        parts = [part.strip() for part in str(f.type).split("|")]
        if f.name not in values or not set(parts) <= {*_SCALARS, "None"}:
            continue
        value = values[f.name]
        if value is None and "None" in parts:
            continue
        allowed = tuple(t for part in parts if part in _SCALARS for t in _SCALARS[part])
        if not isinstance(value, allowed) or (isinstance(value, bool) and bool not in allowed):
            raise FastDPError(f"{where}: {f.name} must be {' or '.join(parts)}, got {value!r}")


def spec_from_dict(data: dict, source: str = "spec") -> BenchSpec:
    """A validated BenchSpec from the TOML's dict (`source` names it in error messages)."""
    data = dict(data)
    sections = {"data": DataSpec, "budget": BudgetSpec, "eval": EvalSpec, "probe": ProbeSpec}
    for key, cls in sections.items():
        data[key] = _section(cls, data.get(key, {}), f"{source} [{key}]")
    raw_variants = data.pop("variants", None) or [{"name": "fastdp"}]
    if not isinstance(raw_variants, list):
        raise FastDPError(f"{source}: variants must be an array of tables ([[variants]])")
    data["variants"] = [_variant(v, f"{source} [[variants]] #{i + 1}") for i, v in
                        enumerate(raw_variants)]  # fmt: skip
    data.setdefault("name", Path(source).stem if source != "spec" else "bench")
    if "tasks" not in data:
        raise FastDPError(f'{source}: no tasks (tasks = ["metaworld/drawer-close"])')
    spec = _section(BenchSpec, data, source)
    _validate(spec, source)
    return spec


def _variant(data, where: str) -> Variant:
    if not isinstance(data, dict):
        raise FastDPError(f"{where} must be a table")
    data = dict(data)
    policy = dict(data.pop("policy", {}))
    for key in VARIANT_SHORTCUTS:
        if key in data:
            policy[key] = data.pop(key)
    data["policy"] = policy
    if "name" not in data:
        raise FastDPError(f"{where} has no name")
    return _section(Variant, data, where)


def _validate(spec: BenchSpec, source: str) -> None:
    """Tasks, settings, protocols, names and every run's configs, before anything is written."""
    from fastdp.envs import get_task
    from fastdp.envs.make import expert_settings
    from fastdp.envs.noise import check_std
    from fastdp.policy.config import BACKBONES, PolicyConfig

    for task in spec.tasks:
        get_task(task)  # FastDPError with close matches
        try:
            expert_settings(task, spec.data.expert_config or None)
        except FastDPError as exc:
            raise FastDPError(f"{source} [data] expert_config, {task}: {exc}") from exc
    check_std(spec.data.action_noise, f"{source} [data] action_noise")
    for name in spec.protocols:
        if name not in PROTOCOLS:
            raise FastDPError(f"{source}: unknown protocol {name!r}; use {', '.join(PROTOCOLS)}")
    for setting in [*spec.settings, *spec.eval.episodes_per_setting]:
        parse_setting(setting)
    policy_keys = {f.name for f in dataclasses.fields(PolicyConfig)}
    names = [v.name for v in spec.variants]
    if len(set(names)) != len(names):
        raise FastDPError(f"{source}: variant names must be unique, got {names}")
    for v in spec.variants:
        where = f"{source} variant {v.name!r}"
        if not NAME.match(v.name):
            raise FastDPError(f"{where}: a name of letters, digits, '_', '.', '-'")
        if v.backbone not in BACKBONES:
            raise FastDPError(f"{where}: backbone must be one of {', '.join(BACKBONES)}")
        if v.unet_preset not in (None, "small", "full") or (v.unet_preset and v.backbone != "unet"):
            raise FastDPError(f"{where}: unet_preset is small or full, for backbone unet")
        unknown = sorted(set(v.policy) - policy_keys)
        if unknown:
            raise FastDPError(f"{where}: unknown policy key {unknown[0]!r}")
        horizon = v.policy.get("horizon", PolicyConfig().horizon)
        for setting in spec.settings_of(v):
            try:
                check_action_steps(parse_setting(setting), horizon)
            except FastDPError as exc:
                raise FastDPError(f"{where}: {exc}") from exc
        for seed in spec.seeds_of(v):
            try:
                spec.train_config(v, seed)
            except FastDPError as exc:
                raise FastDPError(f"{where}: {exc}") from exc
