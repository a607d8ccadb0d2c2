from evprep.cli import main

main(prog_name="evprep")
