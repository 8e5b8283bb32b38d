"""The batched shields: every sub-env of a vector env certified in one vectorized call
(:mod:`~shields.vector.batch_cbf`), and the one-input certification on torch tensors
(:mod:`~shields.vector.torch_filter`), as gymnasium keeps its vector wrappers apart."""
