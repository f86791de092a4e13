"""--resume: the runs an output folder holds, each with its stored config, checked against
what the command line asks (only a larger --generations, or --audit, may change) and its
stored MuJoCo versions against the installed ones (they must be equal), and grouped again
into lockstep groups.  --resume never starts a run.
"""

from __future__ import annotations

import argparse
import json

from mjxevo import config as C
from mjxevo.run.config import DERIVED_CONFIG_KEYS, RunConfig, UsageError, build_config, read_request, with_values
from mjxevo.run.state import check_versions, config_differences, stored_run


def resume_configs(a: argparse.Namespace) -> tuple[list[RunConfig], dict]:
    """The runs in --out to continue, each with its stored config and the values the command
    line gives (which must agree with it, except a larger --generations), and host options.
    Never a new run."""
    req = read_request(a)
    out = a.out
    folders = sorted(p.parent for p in out.glob("*/run.sqlite")) if out.is_dir() else []
    if not folders:
        deeper = sorted(p.parent.parent for p in out.glob("*/*/run.sqlite")) if out.is_dir() else []
        hint = (f"; it is a study folder: `python -m mjxevo.study {out / 'study.toml'} --out {out}` resumes it" if (out / "study.toml").exists()
                else f"; give a folder of runs such as --out {deeper[0]}" if deeper else "")
        raise UsageError(f"--resume: nothing to resume in {out} (no run folder with a run.sqlite){hint}; "
                         "--resume never starts a run: run without it to start one")
    stored = [stored_run(f) for f in folders]
    for st in stored:
        if st.config is None:
            raise UsageError(f"--resume: {st.folder} holds no stored config (it was killed before its first generation): run its command again without --resume")
        if st.config.get("config_version") != C.CONFIG_VERSION:
            raise UsageError(f"--resume: {st.folder} was written by config version {st.config.get('config_version')}, this mjxevo reads version {C.CONFIG_VERSION}")
    pick_c = req.controllers.value if req.controllers else None
    pick_s = req.seeds.value if req.seeds else None
    chosen = [st for st in stored if (pick_c is None or st.config["control"]["n_controllers"] in pick_c)
              and (pick_s is None or st.config["seed"] in pick_s)]
    have = {(st.config["control"]["n_controllers"], st.config["seed"]) for st in stored}
    wanted = [(c, s) for c in (pick_c or sorted({c for c, _ in have})) for s in (pick_s or sorted({s for _, s in have}))]
    absent = [f"c{c}-s{s}" for c, s in wanted if (c, s) not in have] if (pick_c or pick_s) else []
    if absent or not chosen:
        raise UsageError(f"--resume: {out} holds no run {', '.join(absent) or 'of the asked ones'} (it holds {', '.join(st.folder.name for st in stored)}); "
                         "--resume never starts a run: start new ones with another --out")
    configs, differences = [], {}
    for st in chosen:
        base = {k: v for k, v in st.config.items() if k not in DERIVED_CONFIG_KEYS}
        values = with_values(base, req)
        cfg = build_config(values, req, st.config["control"]["n_controllers"], st.config["seed"])
        # auto keeps what the run was decided with (mjxevo.sim.calibrate.decide: stored first)
        asked = dict(cfg.deterministic_dict(), backend=st.config["backend"] if cfg.backend == "auto" else cfg.backend)
        if st.generations > 0:  # a run with no completed generation may start again with anything
            for d in config_differences(st.config, asked):
                path = tuple(d.split(":")[0].split("."))
                differences.setdefault(f"{d} ({req.label(path)})" if path in req.values else d, []).append(st.folder.name)
        configs.append(cfg)
    if differences:
        listed = "; ".join(f"{d}" + (f" [{', '.join(names)}]" if len(names) < len(chosen) else "") for d, names in differences.items())
        raise UsageError(f"--resume: {out} holds runs with a different config: {listed}; "
                         "leave these flags out (--resume --out DIR alone continues with the stored config) or choose another --out")
    check_versions(chosen, quiet=a.quiet)  # the MuJoCo it was run with (RunState checks it again)
    return configs, req.host


def _shared_settings(cfg: RunConfig) -> str:
    """What runs of one lockstep group must share (all but seed, controller count and length)."""
    d = cfg.deterministic_dict()
    d.pop("seed"), d.pop("generations"), d["evolve"].pop("generations"), d["control"].pop("n_controllers")
    return json.dumps(d, sort_keys=True)


def resume_groups(configs: list[RunConfig]) -> list[list[RunConfig]]:
    groups: dict[str, list[RunConfig]] = {}
    for cfg in configs:
        groups.setdefault(_shared_settings(cfg), []).append(cfg)
    return list(groups.values())
