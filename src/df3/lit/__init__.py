"""The LightningModules of every stage (df3's and the baseline's), the parts they are built from, checkpoints."""
