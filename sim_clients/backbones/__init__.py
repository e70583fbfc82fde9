"""Stand-in backbones: policies trained only on the training demonstrations, seeing only what a
VLA sees (two camera images, proprioception, the prompt), served by the unmodified
`openpi_server` in processes of their own."""
