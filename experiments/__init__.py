"""One script per figure; each is `run(config, out_dir)` of a config in configs/experiments/."""
