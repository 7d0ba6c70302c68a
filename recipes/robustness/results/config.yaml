cells:
- instance@100
- concentrated:0.6@100
- ood:0.3@100
- covariate@100
methods:
- bc
- nbcu
- iswbc
- iswbc_paper
- oracle
seeds:
- 0
- 1
steps: 1500
batch_size: 64
lr: 0.001
hidden: 256
default: auto
paper: paper@steps=300@hidden_sizes=256x256
paper_input: classifier
clip_max: 10.0
delta: 0.5
control:
- Hopper-v5:noisy_expert
- Hopper-v5:worse
control_estimators:
- auto
- paper
- crossfit
control_seeds:
- 0
quick: true
report_only: false
out: runs/robustness_quick
jobs: 1
progress: false
verbose: false
