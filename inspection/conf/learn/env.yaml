# The filter in the env (SE-RL, the paper's): PPO learns from the proposed action; the env executes the filtered one.
way: env
