"""Overrides that make a training run small enough for CI: tiny synthetic splits, short clouds, one CPU device."""

TINY = [
    "data.synthetic.train_count=48",
    "data.synthetic.val_count=16",
    "data.synthetic.test_count=16",
    "data.num_points=64",
    "data.batch_size=16",
    "trainer.enable_progress_bar=false",
    "trainer.num_sanity_val_steps=0",
    "trainer.accelerator=cpu",
    "trainer.devices=1",
    "optim.warmup_steps=2",
]
