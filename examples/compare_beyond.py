"""Run the beyond-the-paper examples next to their references and print one table.

    python examples/compare_beyond.py [--rollouts 200] [--out examples_out]

limits_unicycle.toml vs the same problem without limits; two_agents.toml vs one agent from
the midpoint of their starts; receding_unicycle.toml: re-planning vs the fixed-gains policy on
the same noise. Each run writes its folder (figures, summary.json) under --out.
"""
import argparse
import copy
import json
import time
import tomllib
from pathlib import Path

from ergodic_sddp.apps import runs
from ergodic_sddp.io import problem_file

HERE = Path(__file__).resolve().parent


def run(raw, out, rollouts, label):
    loaded = problem_file.parse(raw, HERE)
    t = time.perf_counter()
    summary = runs.solve_to_directory(loaded, out, rollouts=rollouts, log=lambda m: None)
    mc = summary["monte_carlo"]["ergodic_cost"]
    row = {"run": label, "solve_s": summary["solve_seconds"], "iterations": summary["iterations"],
           "converged": summary["converged"], "nominal_ergodic_cost": summary["ergodic_cost"],
           "mc_ergodic_cost_mean": mc["mean"], "mc_ergodic_cost_median": mc["median"],
           "diverged": summary["monte_carlo"]["diverged"], "wall_s": time.perf_counter() - t}
    if "receding_horizon" in summary:
        rh = summary["receding_horizon"]
        row.update(rh_ergodic_cost_mean=rh["ergodic_cost"]["mean"], rh_ergodic_cost_median=rh["ergodic_cost"]["median"],
                   rh_replans=rh["replans"], rh_solve_s=rh["solve_seconds"], rh_diverged=rh["diverged"])
    print(json.dumps(row), flush=True)
    return row


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--rollouts", type=int, default=200)
    ap.add_argument("--receding-rollouts", type=int, default=20)
    ap.add_argument("--out", type=Path, default=Path("examples_out"))
    ap.add_argument("--only", default="", help="comma-separated subset: limits,agents,receding")
    args = ap.parse_args()
    load = lambda name: tomllib.loads((HERE / name).read_text())
    rows = []
    only = set(args.only.split(",")) if args.only else None
    limits = load("limits_unicycle.toml")
    if not only or "limits" in only:
        rows.append(run(limits, args.out / "limits", args.rollouts, "limits"))
        free = copy.deepcopy(limits)
        free.pop("limits")
        rows.append(run(free, args.out / "limits_reference", args.rollouts, "limits: unconstrained reference"))
    if only and "agents" not in only and "receding" not in only:
        return
    agents = load("two_agents.toml")
    rows.append(run(agents, args.out / "two_agents", args.rollouts, "two agents"))
    single = copy.deepcopy(agents)
    single.pop("agents")
    single["dynamics"] = {"model": "unicycle"}
    single["initial"] = {"x0": [5.0, 1.0, 0.0, 1.5707963267948966]}
    single["cost"]["R"] = [0.1, 0.1]
    single["solver"]["guess"] = [0.05, 0.1]
    rows.append(run(single, args.out / "one_agent_reference", args.rollouts, "two agents: single-agent reference"))
    rows.append(run(load("receding_unicycle.toml"), args.out / "receding", args.receding_rollouts,
                    "receding horizon vs fixed gains"))
    (args.out / "comparison.json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
