from sotif.cli import main

raise SystemExit(main())
