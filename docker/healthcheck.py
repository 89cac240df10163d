"""Container healthcheck: exit 0 when the URL (a service's /readyz) answers 200.

Sends the bearer token from $FLOWDANCE_API_KEY when set, since /readyz then needs it.
Standard library only, so it runs in any image.
"""

import os
import sys
import urllib.error
import urllib.request


def main(url: str) -> int:
    request = urllib.request.Request(url)
    key = os.environ.get("FLOWDANCE_API_KEY")
    if key:
        request.add_header("Authorization", f"Bearer {key}")
    try:
        with urllib.request.urlopen(request, timeout=5) as response:
            return 0 if response.status == 200 else 1
    except (urllib.error.URLError, OSError) as exc:
        print(f"{url}: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python healthcheck.py http://127.0.0.1:8000/readyz")
    sys.exit(main(sys.argv[1]))
