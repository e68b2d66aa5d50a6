# Configuration of openapi-python-client for tests/contract.rs: the binary responses (IFC files,
# images) are read as bytes, the spec as text.
project_name_override: bimloc-client
package_name_override: bimloc_client
content_type_overrides:
  application/x-step: application/octet-stream
  image/jpeg: application/octet-stream
  image/png: application/octet-stream
  application/yaml: text/plain
post_hooks: []
