from shared.service_main import main

main("self_supervision")
