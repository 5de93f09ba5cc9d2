"""Camera and trigger-box drivers, opened by URL (`mock://`, `v4l2://`, `aravis://`; serial URLs for the box).

Knows nothing of the appliance, fusion or HTTP.
"""
