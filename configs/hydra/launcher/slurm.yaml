# A SLURM cluster through submitit: python train_sim.py -m hydra/launcher=slurm rnn.beta=0.2,0.5,0.8
# Adjust partition, time and resources to your cluster; see the README.
defaults:
  - submitit_slurm

timeout_min: 30
cpus_per_task: 2
tasks_per_node: 1
mem_gb: 4
nodes: 1
partition: null
array_parallelism: 64
