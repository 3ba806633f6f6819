from whyte.ingest.cli import main

raise SystemExit(main())
