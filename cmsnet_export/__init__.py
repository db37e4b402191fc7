"""cmsnet-export: turn a trained CMSNet into deployable, measured ONNX artefacts."""

__version__ = "0.1.0"
