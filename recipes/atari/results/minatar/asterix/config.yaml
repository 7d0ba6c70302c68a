suite: minatar
games:
- asterix
settings:
- full_replay
- noisy_expert
methods: null
seeds:
- 0
- 1
- 2
- 3
- 4
data: data/minatar
paper: false
torch_threads: null
first: null
expert_ckpt: null
supplementary_ckpts: null
noisy_ckpt: null
steps: 10000
batch_size: 128
lr: 0.00025
iswbc_l2: 0.0001
hidden_sizes: null
clip_max: 5.0
clip_min: null
eval_episodes: 20
eval_max_steps: 10000
accelerator: auto
num_workers: 0
progress_bar: false
estimator: factorised
out: runs/minatar_asterix
jobs: 1
progress: false
verbose: false
logger: csv
