"""dsarsa in your own loop: a Gymnasium env behind an action delay, and dSARSA(λ)X.

Run it with `.venv/bin/python docs/example_api.py` (needs the [gym] extra); the test
suite runs it too (tests/test_gym.py).
"""

import gymnasium as gym
import numpy as np

from dsarsa.deploy.agents import make_agent
from dsarsa.envsvc.wrappers import ActionDelay

env = ActionDelay(gym.make("CliffWalking-v1", max_episode_steps=10_000), delay=3)  # 3 steps late
agent = make_agent("dsarsa-x", env, kmax=6, seed=0)  # slaves k = 0..6; it is not told 3

obs, info = env.reset(seed=0)
for _episode in range(40):
    reward, terminated, truncated = 0.0, False, False
    while (action := agent.act(obs, reward, terminated, truncated)) is not None:
        obs, reward, terminated, truncated, info = env.step(action)
    obs, info = env.reset()

chosen = np.asarray(agent.record.predicted_delay[200:])  # the k whose action was taken
k = int(np.bincount(chosen).argmax())
print(
    f"predicted delay {k} on {100 * np.mean(chosen == k):.0f}% of steps after step 200; "
    f"last 10 returns {agent.record.episode_returns[-10:]}"
)
