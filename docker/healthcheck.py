"""Container healthcheck: exit 0 when the service's GET /readyz answers 200, else 1.

Run by the image's HEALTHCHECK (no curl in the image). It reads CFNET_HTTP_PORT like the service.
"""

import os
import sys
import urllib.error
import urllib.request

port = os.environ.get("CFNET_HTTP_PORT", "8080")
try:
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/readyz", timeout=2.5) as response:
        sys.exit(0 if response.status == 200 else 1)
except (urllib.error.URLError, OSError) as exc:
    sys.stderr.write(f"not ready: {exc}\n")
    sys.exit(1)
