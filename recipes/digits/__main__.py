from recipes.digits.run import main

main()
