"""`tehor evaluate`: the paper's metrics (CD, contact F1, collision; CLIPScore / VQAScore), summaries, dataset adapters."""
