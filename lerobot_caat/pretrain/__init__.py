"""Self-supervised pretraining of CAAT's frozen parts: the tactile encoder and the contact detector."""
