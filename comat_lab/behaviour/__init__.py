"""Training the behaviour policies the datasets are built from: PPO on the single-agent MuJoCo robots
(:mod:`comat_lab.behaviour.train_mujoco`, stable-baselines3) and MAPPO teams on SMAX
(:mod:`comat_lab.behaviour.train_smax`, JAX). What they export, the library loads
(:mod:`comat_core.envs.policies`, :mod:`comat_core.envs.team_policy`); the library never imports them."""
