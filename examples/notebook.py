# %% xneuron from a notebook (cells marked `# %%`; `python examples/notebook.py` runs them all, about a minute)
import gymnasium as gym
import matplotlib.pyplot as plt
import numpy as np

import xneuron_cli as xn

store = xn.Store("runs/notebook")
xn.rollout(store, xn.RolloutConfig(env="metadrive-like", episodes=4, steps=120, seed=0), "metadrive-like")
result = xn.edit(store, "turn_left")  # a bundled target by name: intervene, interpret and locate run first
print(store, result.sentence(), sep="\n")

# %% the found edit in our own gymnasium loop: on at the steps it was found for, off again after
env = gym.make("xneuron/MetaDriveLike-v0")
policy = xn.load_policy("metadrive-like", env.action_space.low, env.action_space.high)
yaw = {}
for edited in (False, True):
    loop = xn.apply(result, env, policy) if edited else env
    obs, info = loop.reset(seed=7)
    yaw[edited] = []
    for t in range(60):
        obs, reward, terminated, truncated, info = loop.step(policy(obs))
        yaw[edited].append(env.unwrapped.attributes()[4])  # yaw_rate, rad/s (left-positive)
        if terminated or truncated:
            break
layer, unit = result.neuron.split(":")
with policy.edited(result):  # the same edit, scoped: every forward inside adds it
    inside = policy.trace(obs)[layer][int(unit)]
print(f"neuron {result.neuron}: {policy.trace(obs)[layer][int(unit)]:.3f} alone, {inside:.3f} inside edited()")

# %% plot
on = np.arange(result.start, result.start + result.duration)
plt.plot(yaw[False], label="policy alone")
plt.plot(yaw[True], label=f"neuron {result.neuron} += {result.value:.3g}")
plt.axvspan(result.start, result.start + result.duration, alpha=0.2, label="edit on")
plt.xlabel("step"), plt.ylabel("yaw rate (rad/s)"), plt.legend()
plt.savefig("runs/notebook.png")
print("wrote runs/notebook.png; mean yaw rate while on:", np.mean(np.array(yaw[True])[on] - np.array(yaw[False])[on]))
