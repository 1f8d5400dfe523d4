"""MeshFIM, the learned regenerator: tokenizer, training samples, network, training and
sampling.  Only this sub-package imports torch (the tokenizer is numpy only)."""
