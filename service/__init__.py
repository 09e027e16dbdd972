"""ScaleScope core: spectral descriptors, retrieval and frequency-scale saliency analysis.

The core is plain functions over NumPy arrays and small frozen dataclasses; it knows nothing about
Flask or Celery. Storage lives in ``service.storage`` and is the only place that talks to a database.
"""

__version__ = "0.1.0"
