from robustrack.cli import main

main()
