"""``python -m autopilot.gcs.dialect [--check]``: regenerate (or check) the generated modules (PROTOCOL_VERSION,
COMPONENT_METADATA)."""

from autopilot.gcs.dialect.regenerate import main

raise SystemExit(main())
