"""Training HRegNet with the paper's recipe (see ``trainer``)."""
