"""Camera and trigger-box drivers, opened by URL (`mock://`, `v4l2://`, `file://`, `aravis://`; serial URLs for the
box) through `drivers.registry`. Contracts in `drivers.base`, options in `drivers.config`, one module per backend.

Knows nothing of the appliance, fusion or HTTP.
"""
