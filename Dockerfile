# motionkit on the CPU, multi-stage: build the release binary (and the Rust example planner),
# then a slim runtime with the shipped models, sample data and examples in
# /usr/local/share/motionkit, where the binary finds them (../share/motionkit beside it).
#
#   docker build -t motionkit .
#   docker run --rm -v "$PWD/out:/work/out" motionkit demo
#   docker run --rm motionkit models list
FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p motionkit-cli -p motionkit-example-idm-planner

FROM debian:bookworm-slim
# python3: the example external planner (examples/planners/cautious.py)
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 \
 && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/target/release/motionkit /usr/local/bin/motionkit
COPY --from=build /src/target/release/idm-planner /usr/local/bin/idm-planner
COPY models /usr/local/share/motionkit/models
COPY data /usr/local/share/motionkit/data
COPY examples /usr/local/share/motionkit/examples
WORKDIR /work
ENTRYPOINT ["motionkit"]
CMD ["--help"]
