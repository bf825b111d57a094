"""``python -m service``: start the HTTP front-end and one worker process per device."""

import sys

if __name__ == "__main__":
    from service.main import main

    sys.exit(main())
