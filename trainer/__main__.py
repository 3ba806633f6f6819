from whyte.trainer.cli import main

raise SystemExit(main())
