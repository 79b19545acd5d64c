from mcps.app.cli import main

main()
