from evvpr.cli import main

main(prog_name="evvpr")
