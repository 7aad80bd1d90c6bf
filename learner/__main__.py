from dfd.learner.cli import main

main()
