"""`fastdp bench`: a declared matrix of tasks x training configs x seeds x inference settings,
trained once per (task, config, seed) and evaluated on the same episodes, with paired tests.

settings (the `cold-N` / `warm-<prior>-N[@F]` grammar and the runner callable of each), cells
(one closed-loop evaluation of a setting, and the top-5 score of a run's training evaluations),
spec (the TOML spec and its presets under `presets/`), jobs (what a worker runs: collect, train,
evaluate, probe), backends (inline, a local process pool, Ray), runner (the resumable matrix),
store (bench.json, git commits), stats (mean +- std, pairs), paper (the paper's numbers), tables,
plots, probe (the open-loop probe).

May import fastdp.envs, fastdp.data, fastdp.sources, fastdp.policy, fastdp.rollout and
fastdp.training. Importing the package is cheap (no torch).
"""
