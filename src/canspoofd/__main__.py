from canspoofd.cli import main

raise SystemExit(main())
