# The precise-edits table (docs/precise-edits.md): every bundled and external policy, its project targets
# edited for about half a second of simulated time (10 steps at dt = 0.05 s; 50 for Walker2d's 0.008 s; 25 for
# BipedalWalker's 0.02 s), and sustained (from the edit's start to the episodes' end) speed and turn targets.
#   python -m xneuron_cli.cli.precise_edits examples/precision.yaml --out runs/precision --markdown docs/precise-edits.md
# Policy paths outside the package are relative to the repository root; `requires` skips a case whose file is absent.
# `units: [neurons, features]` also edits the features of a sparse autoencoder (docs/method.md, "Units") on the
# same rollout, in its own store: the driver and the two Ants of the Table II suites.
episodes: 8
steps: 200
seed: 0
window: 1
repeats: 4
candidates: 5
cases:
  - {policy: metadrive-like, env: metadrive-like, targets: [targets/turn_left.yaml, targets/turn_right.yaml, targets/accelerate.yaml, targets/decelerate.yaml], units: [neurons, features]}
  - {policy: metadrive-like, env: metadrive-like, duration: end, targets: [targets/cruise_faster.yaml, targets/cruise_slower.yaml, targets/drift_left.yaml], units: [neurons, features]}
  - {policy: ant-forward, env: "gym:Ant-v5", targets: &ant [targets/locomotion_turn_left.yaml, targets/locomotion_turn_right.yaml, targets/speed_up.yaml, targets/stop.yaml, targets/jump.yaml], units: [neurons, features]}
  - {policy: ant-forward, env: "gym:Ant-v5", duration: end, targets: &ant_held [targets/stop.yaml, targets/speed_up.yaml, targets/locomotion_turn_left.yaml], units: [neurons, features]}
  - {policy: walker2d-forward, env: "gym:Walker2d-v5", steps: 500, start: 100, duration: 50, targets: &planar [targets/speed_up.yaml, targets/stop.yaml, targets/jump.yaml]}
  - {policy: walker2d-forward, env: "gym:Walker2d-v5", steps: 500, start: 100, duration: end, targets: &planar_held [targets/stop.yaml, targets/speed_up.yaml]}
  - {policy: halfcheetah-forward, env: "gym:HalfCheetah-v5", targets: *planar}
  - {policy: halfcheetah-forward, env: "gym:HalfCheetah-v5", duration: end, targets: *planar_held}
  - {policy: ../shared/external-policies/pd_sac_walker2d.npz, requires: ../shared/external-policies/pd_sac_walker2d.npz, env: "gym:Walker2d-v5", steps: 500, start: 100, duration: 50, targets: *planar}
  - {policy: ../shared/external-policies/pd_sac_walker2d.npz, requires: ../shared/external-policies/pd_sac_walker2d.npz, env: "gym:Walker2d-v5", steps: 500, start: 100, duration: end, targets: *planar_held}
  - {policy: ../shared/external-policies/pd_sac_ant.npz, requires: ../shared/external-policies/pd_sac_ant.npz, env: "gym:Ant-v4", env_kwargs: {use_contact_forces: true}, targets: *ant, units: [neurons, features]}
  - {policy: ../shared/external-policies/pd_sac_ant.npz, requires: ../shared/external-policies/pd_sac_ant.npz, env: "gym:Ant-v4", env_kwargs: {use_contact_forces: true}, duration: end, targets: *ant_held, units: [neurons, features]}
  - {policy: ../shared/external-policies/pd_sac_bipedal_walker.npz, requires: ../shared/external-policies/pd_sac_bipedal_walker.npz, env: "gym:BipedalWalker-v3", steps: 300, start: 75, duration: 25, targets: [targets/speed_up.yaml, targets/stop.yaml]}
  - {policy: ../shared/external-policies/pd_sac_bipedal_walker.npz, requires: ../shared/external-policies/pd_sac_bipedal_walker.npz, env: "gym:BipedalWalker-v3", steps: 300, start: 75, duration: end, targets: *planar_held}
  # The mirror-equivariant Ant (docs/policies.md, `ant-mirror`): located with its twins (docs/method.md, "Twins"),
  # 12 candidates: its sustained turn pair (0:181, 0:53) ranks 4th to 11th on the roundings measured (precise-edits).
  - {policy: checkpoints/ant-mirror-distilled.zip, env: "gym:xneuron/AntBodyFrame-v0", duration: end, twins: true, candidates: 12, targets: [targets/turn_left_gentle.yaml, targets/locomotion_turn_left.yaml, targets/turn_right_gentle.yaml, targets/locomotion_turn_right.yaml, targets/stop.yaml]}
