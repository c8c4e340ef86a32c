"""Training loops (policy; torch.distributed data parallel under torchrun)."""
