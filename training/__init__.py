"""Training the shipped segmentation model (torch, a training extra): see models/MODEL_CARD.md."""
