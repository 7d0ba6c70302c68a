cells:
- covariate@100
- ood:0.3@100
methods:
- iswbc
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
control: []
control_estimators:
- auto
- paper
- crossfit
- conditional
- mixture
control_seeds:
- 0
- 1
- 2
quick: false
report_only: false
out: recipes/robustness/results
jobs: 1
progress: false
verbose: false
