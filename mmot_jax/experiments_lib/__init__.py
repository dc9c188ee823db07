"""Library code of the multi-run experiments (the ablation job); entry points live in experiments/."""
