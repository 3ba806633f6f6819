from whyte.query.cli import main

raise SystemExit(main())
