"""Training on the paper's objective: ``train`` (the loop and its data preparation), ``windows`` (training
windows and the loss mask of eq. (4)/(5)), ``checkpoint`` (resumable state) and ``recipes`` (named presets)."""
