from tokensteer_policy.service import main

raise SystemExit(main())
