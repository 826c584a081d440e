"""scripts/train-scheduler's pieces: the label file (labels.py), the scheduler network (network.py), its
training (training.py) and the loss plot (plot.py). docs/labels.md describes the whole pipeline."""
