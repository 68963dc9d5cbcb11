from andon.cli import main

raise SystemExit(main())
