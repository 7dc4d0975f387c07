from sb3_bcqq.cli import main

main()
