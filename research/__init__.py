"""One-off research scripts: each answered a question about the network; see README.md.

Run from the repository root as modules (``python -m research.plane_sweep ...``). Not part
of the installed packages, of ``make test`` or of the node.
"""
