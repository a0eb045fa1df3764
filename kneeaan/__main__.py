from kneeaan.cli import main

main()
