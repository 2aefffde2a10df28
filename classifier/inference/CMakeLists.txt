# semmap_inference: unary models, CRF/MRF inference backends and their training.
