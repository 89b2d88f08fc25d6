"""zenvio: cooperative visual-inertial localization and mapping over Zenoh."""
__version__ = "0.1.0"
