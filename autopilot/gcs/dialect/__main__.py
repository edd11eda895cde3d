"""``python -m autopilot.gcs.dialect [--check]``: regenerate (or check) the generated PROTOCOL_VERSION module."""

from autopilot.gcs.dialect.regenerate import main

raise SystemExit(main())
