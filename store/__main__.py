from whyte.store.cli import main

raise SystemExit(main())
