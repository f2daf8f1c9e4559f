from sdfrender.cli import main

raise SystemExit(main())
