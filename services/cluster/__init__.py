"""The reward and flow services on a Ray cluster (Ray Serve): the optional extra ``ray``.

Nothing else in services/ imports this package, so the services run without Ray installed.
"""
