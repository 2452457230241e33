"""``python -m service.control``: the control process (:mod:`service.control.server`)."""

from service.control.server import main

raise SystemExit(main())
