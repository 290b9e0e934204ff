"""Is each behaviour's located X-neuron among the neurons the aimed screen kept? On every seed of a reproduce run.

Run as PYTHONPATH=. .venv/bin/python scripts/screen_located.py runs/reproduce [SUITE ...] [--refine Q ...]
(docs/performance.md, "Screening").

For every suite and rollout seed with both an ``X-neuron w=1`` store (``w1``) and its screened twin
(``w1-screen32``), and for every behaviour the screen was aimed at: the full row's located X-neuron (locate's first
candidate), whether the screen kept it (``screen_kept``: its top K, the per-direction and the per-target neurons),
whether it was branched at all (kept or in the random check sample), and its rank in the screen's own ranking for
that behaviour (what ``--screen-per-target`` keeps the first of; "-" when the screen's estimates leave it out of
Eq. 5's pool). Reads the stores only.

``--refine Q`` also simulates a second pass that is not built: for each behaviour, branch every neuron not yet
branched whose screened preference distance, less the Q-quantile of (screened - exact distance) over the branched
neurons, is within the best exact distance among the branched ones in Eq. 5's pool. The full store has every
neuron's exact effect, so the script can say how many such a pass would add and whether the located X-neuron would
then be branched.
"""

import sys
from pathlib import Path

import numpy as np
import zarr

from xneuron_cli.config import Target
from xneuron_cli.method.effects import (
    attribute_scale,
    distances,
    effect,
    eq5_alpha,
    impact,
    preference,
    preference_factor,
    rank,
    target_vector,
)
from xneuron_cli.method.screen import DEFAULT_BETA
from xneuron_cli.store.records import RolloutInfo


def rows(seed_dir: Path, refine: float | None = None) -> tuple[list[dict], int]:
    full, screened = zarr.open_group(seed_dir / "w1", mode="r"), zarr.open_group(seed_dir / "w1-screen32", mode="r")
    group, made = screened["intervene"], RolloutInfo.of(screened["rollout"])
    config = group.attrs["config"]
    kept, checked = set(group.attrs["screen_kept"]), set(group.attrs["screen_checked"])
    scale = attribute_scale(screened["rollout"]["attributes"][:], config.get("normalize", "none"))
    estimate = effect(group["screen"][:] / scale)
    imp, pref = impact(estimate), preference(estimate)
    pf, alpha = preference_factor(pref), eq5_alpha(imp, None)
    exact = effect(full["intervene"]["delta"][:] / scale)
    branched_set = np.array(sorted(kept | checked))
    exact_pref, exact_imp = preference(exact), impact(exact)
    pool = branched_set[(exact_imp[branched_set] > eq5_alpha(exact_imp[branched_set], None))
                        & (preference_factor(exact_pref)[branched_set] > DEFAULT_BETA)]  # fmt: skip
    rest, added, out = np.setdiff1d(np.arange(len(imp)), branched_set), set(), []
    for name, delta in config["screen_targets"].items():
        target = target_vector(Target(name=name, delta=delta), made.attribute_names, made.env) / scale
        order = list(rank(imp, pf, distances(pref, target), alpha, DEFAULT_BETA))
        located = int(full["locate"][name]["ranking"][0])
        extra = set()
        if refine is not None:
            screened_d, exact_d = distances(pref, target), distances(exact_pref, target)
            margin = np.quantile(screened_d[branched_set] - exact_d[branched_set], refine)
            extra = set(rest[screened_d[rest] - margin <= exact_d[pool].min()].tolist())
            added |= extra
        out.append({"behaviour": name, "neuron": str(full["locate"][name]["neuron"][located]), "kept": located in kept,
                    "branched": located in kept | checked, "rank": order.index(located) + 1 if located in order else None,
                    "n_kept": len(kept), "refined": located in kept | checked | extra})  # fmt: skip
    return out, len(added)


def main() -> None:
    args = sys.argv[1:]
    refine = float(args[args.index("--refine") + 1]) if "--refine" in args else None
    if refine is not None:
        del args[args.index("--refine") : args.index("--refine") + 2]
    root = Path(args[0])
    suites = args[1:] or sorted(p.name for p in root.iterdir() if (p / "stores").is_dir())
    total = kept = branched = refined = 0
    added = []
    for suite in suites:
        for seed_dir in sorted((root / suite / "stores").iterdir()):
            if not ((seed_dir / "w1").is_dir() and (seed_dir / "w1-screen32").is_dir()):
                continue
            found, n_added = rows(seed_dir, refine)
            added.append(n_added)
            refined += sum(r["refined"] for r in found)
            total, kept, branched = total + len(found), kept + sum(r["kept"] for r in found), branched + sum(r["branched"] for r in found)
            missed = [f"{r['behaviour']} {r['neuron']} (rank {r['rank'] or '-'})" for r in found if not r["kept"]]
            ranks = [r["rank"] for r in found if r["rank"]]
            print(f"{suite} {seed_dir.name}: kept {found[0]['n_kept']}; located kept {sum(r['kept'] for r in found)}/{len(found)}; "
                  f"worst rank {max(ranks) if ranks else '-'}; not kept: {', '.join(missed) or 'none'}"
                  + (f"; a refine pass at {refine:g} adds {n_added}" if refine is not None else ""))
    print(f"all: located X-neuron kept {kept}/{total}, branched {branched}/{total}" + (
        f"; after a refine pass at {refine:g}: {refined}/{total}, adding a median {np.median(added):g} "
        f"(at most {max(added)}) a store" if refine is not None else ""))


if __name__ == "__main__":
    main()
