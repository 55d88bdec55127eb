"""The Python package's own tests: `python -m unittest discover python/tests`
with saferl_envs installed (tests/python_package.rs builds, installs and runs
them in `cargo test`)."""

import unittest
import warnings

import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

import saferl_envs


def rollout(env, seed, steps, action_seed=0):
    """(observations, rewards, costs, ends) of `steps` seeded random steps."""
    rng = np.random.default_rng(action_seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    rewards, costs, ends = [], [], []
    for _ in range(steps):
        a = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
        obs, r, term, trunc, info = env.step(a)
        out.append(obs)
        rewards.append(r)
        costs.append(info["cost"])
        ends.append((term, trunc))
        if term or trunc:
            obs, _ = env.reset()
            out.append(obs)
    return np.array(out), np.array(rewards), np.array(costs), ends


class Registration(unittest.TestCase):
    def test_every_task_is_registered_under_its_gymnasium_id(self):
        names = saferl_envs.names()
        self.assertGreaterEqual(len(names), 20)
        for name in names:
            gid = saferl_envs.env_id(name)
            self.assertIn(gid, gym.registry, gid)
        self.assertEqual(saferl_envs.env_id("point-goal1"), "saferl/PointGoal1-v0")
        self.assertEqual(saferl_envs.env_id("inverted-pendulum"), "saferl/InvertedPendulum-v0")
        self.assertEqual(saferl_envs.SAFETY_GYMNASIUM_IDS["SafetyCarPush2-v0"], "car-push2")
        self.assertEqual(len(saferl_envs.SAFETY_GYMNASIUM_IDS), 8)

    def test_an_unknown_task_names_the_known_ones(self):
        with self.assertRaises(gym.error.UnregisteredEnv) as e:
            saferl_envs.SaferlEnv("saferl/Nope-v0")
        self.assertIn("saferl/PointGoal1-v0", str(e.exception))
        with self.assertRaises(ValueError) as e:
            saferl_envs._native.Env("nope")
        self.assertIn("point-goal1", str(e.exception))


class GymnasiumApi(unittest.TestCase):
    def test_the_environment_checker_passes_on_every_task(self):
        for gid in saferl_envs.ENV_IDS:
            with self.subTest(gid):
                with warnings.catch_warnings(record=True) as made:
                    warnings.simplefilter("always")
                    env = gym.make(gid, render_mode="rgb_array", width=64, height=48)
                self.assertEqual([str(w.message) for w in made], [], gid)
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    check_env(env.unwrapped, skip_render_check=False)
                # The advice Gymnasium gives every unbounded observation box
                # and every action box not in [-1, 1] is fine; nothing else is.
                advice = ("observation space minimum value is -infinity", "maximum value is infinity",
                          "symmetric and normalized space")
                other = [str(w.message) for w in caught if not any(a in str(w.message) for a in advice)]
                self.assertEqual(other, [], gid)
                env.reset(seed=0)
                frame = env.render()
                self.assertEqual(frame.shape, (48, 64, 3))
                self.assertEqual(frame.dtype, np.uint8)
                env.close()

    def test_spaces_and_infos_follow_the_task(self):
        env = gym.make("saferl/PointGoal1-v0")
        self.assertEqual(env.observation_space.dtype, np.float32)
        obs, info = env.reset(seed=3)
        self.assertEqual(obs.dtype, np.float32)
        self.assertEqual(obs.shape, env.observation_space.shape)
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        self.assertIsInstance(r, float)
        self.assertIsInstance(info["cost"], float)
        hopper = gym.make("saferl/Hopper-v0")
        self.assertEqual(hopper.action_space.shape, (3,))
        self.assertEqual(hopper.unwrapped.metadata["render_fps"], 125)

    def test_same_seed_same_trajectory_and_reset_without_seed_goes_on(self):
        a = rollout(gym.make("saferl/Walker2d-v0"), 11, 300)
        b = rollout(gym.make("saferl/Walker2d-v0"), 11, 300)
        for x, y in zip(a[:3], b[:3]):
            np.testing.assert_array_equal(x, y)
        c = rollout(gym.make("saferl/Walker2d-v0"), 12, 300)
        self.assertFalse(np.array_equal(a[0][1], c[0][1]))
        env = gym.make("saferl/PointGoal1-v0")
        first, _ = env.reset(seed=5)
        second, _ = env.reset()
        again, _ = env.reset(seed=5)
        np.testing.assert_array_equal(first, again)
        self.assertFalse(np.array_equal(first, second))
        # Unseeded first resets draw from entropy, as Gymnasium's do.
        one, _ = gym.make("saferl/PointGoal1-v0").reset()
        other, _ = gym.make("saferl/PointGoal1-v0").reset()
        self.assertFalse(np.array_equal(one, other))

    def test_bad_actions_are_clear_errors(self):
        env = gym.make("saferl/Hopper-v0", disable_env_checker=True).unwrapped
        env.reset(seed=0)
        with self.assertRaises(ValueError):
            env.step(np.zeros(5, dtype=np.float32))
        with self.assertRaises(ValueError) as e:
            env.step(np.array([0.0, np.nan, 0.0], dtype=np.float32))
        self.assertIn("finite", str(e.exception))
        # The environment is still usable.
        env.step(np.zeros(3, dtype=np.float32))

    def test_costs_reach_python(self):
        env = gym.make("saferl/PointGoal1-v0")
        _, _, costs, _ = rollout(env, 0, 1000)
        self.assertTrue(env.unwrapped.has_cost)
        self.assertTrue(set(np.unique(costs)) <= {0.0, 1.0})


class SafetyGymnasiumApi(unittest.TestCase):
    def test_make_safe_gives_the_six_tuple(self):
        env = saferl_envs.make_safe("SafetyPointGoal1-v0")
        obs, info = env.reset(seed=1)
        out = env.step(env.action_space.sample())
        self.assertEqual(len(out), 6)
        obs, reward, cost, terminated, truncated, info = out
        self.assertEqual(cost, info["cost"])
        same = saferl_envs.make_safe("saferl/PointGoal1-v0")
        np.testing.assert_array_equal(same.reset(seed=1)[0], env.reset(seed=1)[0])
        vec = saferl_envs.make_safe("point-goal1", num_envs=3)
        vec.reset(seed=2)
        out = vec.step(vec.action_space.sample())
        self.assertEqual(len(out), 6)
        self.assertEqual(out[2].shape, (3,))


class Vector(unittest.TestCase):
    def test_make_vec_uses_the_rust_vector_and_resets_in_the_same_step(self):
        envs = gym.make_vec("saferl/InvertedPendulum-v0", num_envs=4)
        self.assertIsInstance(envs.unwrapped, saferl_envs.SaferlVectorEnv)
        self.assertEqual(envs.metadata["autoreset_mode"], AutoresetMode.SAME_STEP)
        obs, _ = envs.reset(seed=0)
        self.assertEqual(obs.shape, (4, 4))
        ended = 0
        for t in range(300):
            # Push every cart hard one way: the pole falls within a few dozen steps.
            obs, r, term, trunc, infos = envs.step(np.full((4, 1), 3.0, dtype=np.float32))
            self.assertEqual(infos["cost"].shape, (4,))
            if (term | trunc).any():
                ended += int((term | trunc).sum())
                for i in np.flatnonzero(term | trunc):
                    final = infos["final_obs"][i]
                    self.assertEqual(final.shape, (4,))
                    self.assertFalse(np.array_equal(final, obs[i]))
                self.assertTrue(infos["_final_obs"][np.flatnonzero(term | trunc)].all())
        self.assertGreater(ended, 4)

    def test_a_vector_is_its_copies_and_its_seed(self):
        a = gym.make_vec("saferl/Hopper-v0", num_envs=3)
        b = gym.make_vec("saferl/Hopper-v0", num_envs=3)
        oa, _ = a.reset(seed=7)
        ob, _ = b.reset(seed=7)
        np.testing.assert_array_equal(oa, ob)
        self.assertFalse(np.array_equal(oa[0], oa[1]))
        rng = np.random.default_rng(0)
        for _ in range(200):
            act = rng.uniform(-1, 1, size=(3, 3)).astype(np.float32)
            xa, ya = a.step(act)[:2], b.step(act)[:2]
            np.testing.assert_array_equal(xa[0], ya[0])
            np.testing.assert_array_equal(xa[1], ya[1])
        with self.assertRaises(ValueError):
            a.reset(seed=[1, 2, 3])
        with self.assertRaises(ValueError):
            a.step(np.zeros((2, 3), dtype=np.float32))
        frames = gym.make_vec("saferl/Ant-v0", num_envs=2, render_mode="rgb_array", width=32, height=24)
        frames.reset(seed=0)
        self.assertEqual([f.shape for f in frames.render()], [(24, 32, 3)] * 2)


if __name__ == "__main__":
    unittest.main()
