from dfd.worker.cli import main

main()
