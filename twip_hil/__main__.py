from twip_hil.cli import main

main()
