"""A learned visuomotor backbone (PyTorch): a convolutional encoder per camera with FiLM
conditioning on the prompt and a spatial-softmax readout, the state, and a head that predicts
a chunk of actions. Trained on the training demonstrations only; served by openpi's server."""
