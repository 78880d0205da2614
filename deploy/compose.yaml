# A team on containers (not used by the tests; there is no Docker on the CI machines).
# Every service runs the same image with `pip install .`; the router is a Python Zenoh session.
#   docker compose -f deploy/compose.yaml up --scale robot=0   # then start robots by hand
x-sweepteam: &sweepteam
  build: { context: .., dockerfile_inline: "FROM python:3.11-slim\nCOPY . /src\nRUN pip install /src\n" }
  environment: { PYTHONUNBUFFERED: "1" }
services:
  router:
    <<: *sweepteam
    command: sweepteam router --listen tcp/0.0.0.0:7447
  world:
    <<: *sweepteam
    command: sweepteam world --connect tcp/router:7447 --map office --robots 4 --mode lockstep
  monitor:
    <<: *sweepteam
    command: sweepteam monitor --connect tcp/router:7447 --out /out/run --robots 4
    volumes: ["./out:/out"]
  robot1: { <<: *sweepteam, command: sweepteam robot --connect tcp/router:7447 --id 1 --start 1,1 }
  robot2: { <<: *sweepteam, command: sweepteam robot --connect tcp/router:7447 --id 2 --start 1,118 }
  robot3: { <<: *sweepteam, command: sweepteam robot --connect tcp/router:7447 --id 3 --start 78,1 }
  robot4: { <<: *sweepteam, command: sweepteam robot --connect tcp/router:7447 --id 4 --start 78,118 }
