# python -m inspection.reproduce scale=fast install_policies=true (10 seeds per variant, fast preset,
# 2e6 steps; best: highest mean reward, baseline: the median run; docs/training.md "Seeds and selection")
best_all:
  path: best_all.pt
  source: outputs/reproduce/fast/train/obs-all_seed-9
  reward: 9.113786298704264
  seed: 9
  steps: 2007040
baseline_all:
  path: baseline_all.pt
  source: outputs/reproduce/fast/train/obs-all_seed-5
  reward: 8.920313470264071
  seed: 5
  steps: 2007040
best_none:
  path: best_none.pt
  source: outputs/reproduce/fast/train/obs-none_seed-9
  reward: 6.9733319985147535
  seed: 9
  steps: 2007040
baseline_none:
  path: baseline_none.pt
  source: outputs/reproduce/fast/train/obs-none_seed-7
  reward: 5.292475069001551
  seed: 7
  steps: 2007040
