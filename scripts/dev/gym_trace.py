"""Runs Gymnasium's LunarLander-v3 with blendlab's random stream (xoshiro256** seeded through
SplitMix64, drawn in the same order), so that both see the same terrain, initial push and
engine dispersion, and prints the trajectory in the format of `cargo run -p blendlab-env
--example trace`. A development tool for checking the port's physics step by step.

    .venv-bench/bin/python scripts/dev/gym_trace.py SEED [continuous]
"""
import sys
import numpy as np
from gymnasium.envs.box2d.lunar_lander import LunarLander, heuristic

M = (1 << 64) - 1


def splitmix64(x):
    x = (x + 0x9E3779B97F4A7C15) & M
    z = x
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & M
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & M
    return x, z ^ (z >> 31)


def rotl(v, k):
    return ((v << k) | (v >> (64 - k))) & M


class BlendlabRng:
    def __init__(self, seed):
        s, x = [], seed
        for _ in range(4):
            x, z = splitmix64(x)
            s.append(z)
        self.s = s

    def next_u64(self):
        s = self.s
        result = (rotl((s[1] * 5) & M, 7) * 9) & M
        t = (s[1] << 17) & M
        s[2] ^= s[0]; s[3] ^= s[1]; s[1] ^= s[2]; s[0] ^= s[3]; s[2] ^= t
        s[3] = rotl(s[3], 45)
        return result

    def uniform(self, low=0.0, high=1.0, size=None):
        one = lambda: low + (high - low) * ((self.next_u64() >> 11) * (1.0 / (1 << 53)))
        n = size if isinstance(size, int) or size is None else int(np.prod(size))
        return one() if n is None else np.array([one() for _ in range(n)])

    def integers(self, low, high):
        return low + ((self.next_u64() * (high - low)) >> 64)


seed = int(sys.argv[1])
continuous = len(sys.argv) > 2 and sys.argv[2] == "continuous"
env = LunarLander(continuous=continuous)
env.reset(seed=0)
env._np_random = BlendlabRng(seed)
obs, _ = env.reset()
print("reset", [round(float(v), 7) for v in obs])
total, step = 0.0, 0
while True:
    a = heuristic(env, obs)
    obs, r, term, trunc, _ = env.step(a)
    total += r
    step += 1
    print(f"{step:4} a={a} x={obs[0]:+.3f} y={obs[1]:+.3f} vx={obs[2]:+.3f} vy={obs[3]:+.3f} ang={obs[4]:+.3f} w={obs[5]:+.3f} legs={int(obs[6])}{int(obs[7])} r={r:+.2f}")
    if term or trunc or step >= 1000:
        print(f"return {total:.1f}")
        break
