# semmap_features: per-point features and neighbourhood graphs.
