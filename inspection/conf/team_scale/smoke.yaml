# Every stage at tiny budgets: nothing is trained to quality (about a minute on 2 cores).
name: smoke
team_sizes: [1, 2]
seeds: 2
obs: none
ppo: fast
total_steps: 2048
launcher: basic
train_overrides: [ppo.num_envs=16, ppo.batch_size=2048, ppo.minibatch_size=1024, ppo.epochs=1, train.eval_episodes=0,
                  env.max_steps=100]
episodes: 3
max_steps: 60
