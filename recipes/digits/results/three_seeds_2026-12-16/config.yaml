settings:
- symmetric:0.4
- pairflip:0.6
methods:
- bc
- nbcu
- iswbc
- iswbc_paper
- oracle
seeds:
- 0
- 1
- 2
n_trusted: 100
test_fraction: 0.3
steps: 1500
batch_size: 64
lr: 0.001
hidden: 256
estimator_steps: 500
refine_steps: 1000
rounds: 3
refine: auto
delta: 0.5
disc_steps: 300
disc_lr: 0.001
disc_hidden: 256
disc_weight_decay: 0.0001
clip_max: 10.0
disc_input: classifier
refresh_every: 10
out: runs/digits_auto
jobs: 1
progress: false
verbose: false
logger: csv
