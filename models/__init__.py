"""PyTorch modules of the SaliencyI2PLoc model family: no file I/O, no tracking, no CLI."""
