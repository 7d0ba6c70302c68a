cells:
- symmetric:0.4@100
- pairflip:0.45@100
- concentrated:0.6@100
- instance@100
- ood:0.3@100
- covariate@100
- symmetric:0.4@10
- symmetric:0.4@1000
- instance@10
- instance@1000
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
- Hopper-v5:expert_random
- Hopper-v5:worse
- Hopper-v5:worse:1
- HalfCheetah-v5:worse
- Walker2d-v5:worse
- Ant-v5:worse
control_estimators:
- auto
- paper
- crossfit
- conditional
- mixture
control_seeds:
- 0
quick: false
report_only: false
out: runs/robustness_quick
jobs: 1
progress: false
verbose: false
