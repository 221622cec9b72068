"""Frame matching: local features, global descriptors, verified matches, temporal alignment.

Stages, each ``main(conf, inputs, outputs)`` writing a cache the next one reads:
features → retrieval (global descriptors + candidate pairs) → matches (verified) → align."""
