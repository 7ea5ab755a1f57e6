"""Training: the train state and step, the loop, checkpoints, preemption, the loss and seeds
side by side (tofjax.training.train is the run: `train_and_evaluate(config, workdir)`)."""
