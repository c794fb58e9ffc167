from jaxplatoon.cli import main

raise SystemExit(main())
