# One image for every node of the lab: `hil plant`, `hil netem`, `hil controller`, ...
FROM python:3.11-slim
WORKDIR /app
# Dependencies first, in a layer of their own: it changes only with pyproject.toml.
COPY pyproject.toml README.md ./
RUN pip install --no-cache-dir $(python -c "import tomllib; \
print(' '.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))")
COPY hil ./hil
COPY plant_node ./plant_node
COPY controller_node ./controller_node
COPY netem ./netem
RUN pip install --no-cache-dir --no-deps . && hil --version
ENTRYPOINT ["hil"]
