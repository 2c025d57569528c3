from shared.service_main import main

main("simulator")
