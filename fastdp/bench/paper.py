"""The FastDP paper's success rates (%, mean and std over 3 seeds, DP3's top-5 protocol).

Shi & Zhang, "FastDP: Deployable Diffusion Policy for Fast Inference Speed" (UT Austin), Tables 4,
5 and 6 (copied from /work/shared/fastdp-paper.md). Keys are fastdp task ids.
"""

from __future__ import annotations

_TASKS = {
    "Hammer": "adroit/hammer",
    "Door": "adroit/door",
    "Pen": "adroit/pen",
    "Assembly": "metaworld/assembly",
    "Disassemble": "metaworld/disassemble",
    "Stick-Push": "metaworld/stick-push",
}

# Table 4 (T_p = 8, 10 inference steps; FastDP w/ warm-up: 5 steps): DP3 (UNet), FastDP w/o and
# w/ warm-up
_TABLE4 = {
    "Hammer": ((100, 0), (85, 2), (87, 1)),
    "Door": ((62, 4), (56, 11), (56, 7)),
    "Pen": ((43, 6), (47, 6), (54, 2)),
    "Assembly": ((99, 1), (79, 16), (100, 0)),
    "Disassemble": ((69, 4), (84, 7), (85, 9)),
    "Stick-Push": ((97, 4), (100, 0), (95, 8)),
}
# Table 5 (FastDP w/ warm-up, T_p = 8): steps 3, 5, 10
_TABLE5 = {
    "Hammer": ((83, 2), (87, 1), (88, 2)),
    "Door": ((57, 5), (56, 7), (57, 7)),
    "Pen": ((49, 4), (54, 2), (51, 3)),
    "Assembly": ((100, 0), (100, 0), (99, 1)),
    "Disassemble": ((87, 6), (85, 9), (82, 9)),
    "Stick-Push": ((99, 1), (95, 8), (100, 0)),
}
# Table 6 (FastDP w/o warm-up, 10 steps): T_p 8, 16, 32
_TABLE6 = {
    "Hammer": ((85, 2), (81, 2), (72, 4)),
    "Door": ((56, 11), (55, 4), (56, 4)),
    "Pen": ((47, 6), (50, 3), (49, 6)),
    "Assembly": ((79, 16), (96, 3), (99, 1)),
    "Disassemble": ((84, 7), (84, 5), (86, 2)),
    "Stick-Push": ((100, 0), (100, 0), (100, 0)),
}


def _by_task(table: dict, columns: tuple) -> dict[str, dict]:
    return {_TASKS[k]: dict(zip(columns, v, strict=True)) for k, v in table.items()}


# task -> column -> (mean %, std %)
TABLE4 = _by_task(_TABLE4, ("dp3", "fastdp", "fastdp-warmup"))
TABLE5 = _by_task(_TABLE5, (3, 5, 10))
TABLE6 = _by_task(_TABLE6, (8, 16, 32))


def table4_column(backbone: str, setting: str) -> str | None:
    """Which Table 4 column a (backbone, setting) row of ours sits beside."""
    if backbone == "unet" and setting == "cold-10":
        return "dp3"
    if backbone == "mamba" and setting == "cold-10":
        return "fastdp"
    if backbone == "mamba" and setting in ("warm-history-5", "warm-history-5~0.3"):
        return "fastdp-warmup"
    return None
