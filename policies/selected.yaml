best_none:
  path: best_none.pt
  source: outputs/multirun/table3/+obs=none,ppo=fast,seed=1,train.total_steps=2000000
  reward: 6.685043913497066
  seed: 1
  steps: 2007040
baseline_none:
  path: baseline_none.pt
  source: outputs/multirun/table3/+obs=none,ppo=fast,seed=2,train.total_steps=2000000
  reward: 0.2622152533560588
  seed: 2
  steps: 2007040
best_all:
  path: best_all.pt
  source: outputs/multirun/table3/+obs=all,ppo=fast,seed=3,train.total_steps=2000000
  reward: 9.248244560249054
  seed: 3
  steps: 2007040
baseline_all:
  path: baseline_all.pt
  source: outputs/multirun/table3/+obs=all,ppo=fast,seed=2,train.total_steps=2000000
  reward: 8.929804232125832
  seed: 2
  steps: 2007040
