"""Training: the loop every model shares, one trainer per model family, finetuning."""
