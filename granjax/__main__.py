from granjax._cli import main


raise SystemExit(main())
