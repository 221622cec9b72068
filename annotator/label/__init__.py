"""The labelling stage: object tracks (from prompts, ground truth or proposals) → warp-and-segment labels."""
