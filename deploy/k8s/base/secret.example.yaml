# The tokens Secret the engine pods read (not part of kustomization.yaml, so placeholder
# tokens are never applied by accident). Either create it directly:
#   kubectl -n andon create secret generic andon-tokens \
#     --from-literal=ANDON_OPERATOR_TOKEN="$(python3 -c 'import secrets; print(secrets.token_urlsafe(32))')" \
#     --from-literal=ANDON_VIEWER_TOKEN="$(python3 -c 'import secrets; print(secrets.token_urlsafe(32))')"
# or copy this file outside the repository, replace both values, and kubectl apply it.
apiVersion: v1
kind: Secret
metadata:
  name: andon-tokens
  namespace: andon
type: Opaque
stringData:
  ANDON_OPERATOR_TOKEN: change-me-operator-token
  ANDON_VIEWER_TOKEN: change-me-viewer-token
