"""The registration node: parameters, decoding, messages, diagnostics, DDS, TF mount."""
