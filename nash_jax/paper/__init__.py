"""The paper's case study on the intersection game ("Learning Nash Equilibrial Hamiltonian
for Two-Player Collision-Avoiding Interactions"): its experiment of collision % and co-state
error against training-set size (`_experiment`), the report built from it (`_report`), and
its figures (`_figures`, `_plot`). The command line runs them (`nash-jax reproduce`,
`nash-jax plot`; docs/CLI.md)."""

from ._experiment import ExperimentConfig as ExperimentConfig, run_experiment as run_experiment
