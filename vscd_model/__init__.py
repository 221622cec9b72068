"""VSCDNet: the paper's video scene change detection model (model, training, inference)."""
