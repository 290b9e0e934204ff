"""Would pooling each neuron's effect with its twin's mirrored effect rank the good turn neurons higher?

Run as PYTHONPATH=. .venv/bin/python scripts/symmetrised_rank.py STORE (an interpreted store of the mirror student,
e.g. runs/reproduce/ant-mirror/stores/s0/w1; docs/policies.md, "Located with its twins").

Why: in a mirror-equivariant policy the twin's effect, mirrored, is the neuron's own effect on mirrored states, so
(I_n + M I_twin(n)) / 2 is the neuron's effect over both chiralities of the rollout. Prints the plain and the pooled
Eq. 5 rankings (top 6) for the turn and stop targets.
"""

import sys

from xneuron_cli.config import load_target
from xneuron_cli.method.effects import distances, eq5_alpha, impact, preference, preference_factor, rank, target_vector
from xneuron_cli.method.interpret import scale_of
from xneuron_cli.method.twins import store_twins
from xneuron_cli.sim.pair import open_from_store
from xneuron_cli.store import Store
from xneuron_cli.store.records import RolloutInfo
from xneuron_cli.training.mirror import apply

TARGETS = ("turn_left_gentle", "locomotion_turn_left", "turn_right_gentle", "locomotion_turn_right", "stop")


def main() -> None:
    store = Store(sys.argv[1], create=False)
    info = RolloutInfo.read(store)
    effect = store.group("interpret")["effect"][:]
    env, policy = open_from_store(store)
    mirror, twin = env.attribute_mirror, store_twins(store, policy, env.observation_mirror)
    env.close()
    half = info.layer_sizes[0]
    pooled = (effect + apply(mirror, effect[twin])) / 2
    for name in TARGETS:
        target = load_target(f"examples/targets/{name}.yaml")
        vector = target_vector(target, info.attribute_names, info.env) / scale_of(store)
        shown = []
        for e in (effect, pooled):
            imp, pref = impact(e), preference(e)
            ranked = rank(imp, preference_factor(pref), distances(pref, vector), eq5_alpha(imp, None), 0.1)
            shown.append([f"{n // half}:{n % half}" for n in ranked[:6]])
        print(name, "plain", shown[0], "pooled", shown[1])


if __name__ == "__main__":
    main()
