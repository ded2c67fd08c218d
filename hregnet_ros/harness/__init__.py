"""The other side of a running registration_node, and the node benchmarks."""
