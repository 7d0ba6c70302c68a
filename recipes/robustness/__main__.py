from recipes.robustness.run import main

main()
