"""The native sweep engine: a C kernel generated from the model's own jaxpr (see `engine`)."""
