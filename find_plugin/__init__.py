"""find-plugin: FiND (Focusing in Noisy Domain) for confocal microscopes, as a PyMeasure plugin."""

__version__ = "0.1.0"
