# One image for every node of the lab: `hil plant`, `hil netem`, `hil controller`, ...
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY hil ./hil
COPY plant_node ./plant_node
COPY controller_node ./controller_node
COPY netem ./netem
RUN pip install --no-cache-dir . && hil --version
ENTRYPOINT ["hil"]
