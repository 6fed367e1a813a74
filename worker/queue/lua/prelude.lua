-- Shared helpers, prepended to every script. ARGV[1] is always the key prefix.
local P = ARGV[1]
local function transition(key, id, new_status)
  local f = redis.call('HMGET', key, 'status', 'preset', 'seq')
  local old, preset, seq = f[1], f[2], f[3]
  if old == 'queued' then redis.call('ZREM', P .. 'queued:' .. preset, id) end
  if old == 'running' then redis.call('ZREM', P .. 'running:' .. preset, id) end
  if new_status == 'queued' then redis.call('ZADD', P .. 'queued:' .. preset, seq, id) end
  if new_status == 'running' then redis.call('ZADD', P .. 'running:' .. preset, seq, id) end
  redis.call('HSET', key, 'status', new_status)
end
local function finish(key, id, new_status, now, expires_at, record_ttl_s, code, message)
  transition(key, id, new_status)
  redis.call('HSET', key, 'finished_at', now, 'expires_at', expires_at)
  if code ~= '' then redis.call('HSET', key, 'error_code', code, 'error_message', message) end
  redis.call('HDEL', key, 'payload', 'lease_token')
  local s = redis.call('HMGET', key, 'stream', 'entry_id')
  redis.call('XACK', s[1], 'workers', s[2])
  redis.call('XDEL', s[1], s[2])
  redis.call('EXPIRE', key, record_ttl_s)
end
local function holds(key, token)
  local f = redis.call('HMGET', key, 'status', 'lease_token')
  return f[1] == 'running' and f[2] == token
end
