"""The versioned API (``/api/v1``): its routes, request plumbing and bodies. The
application that serves it with the dashboard is ``flocktwin.cloud.app``."""
