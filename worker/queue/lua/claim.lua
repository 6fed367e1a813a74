-- KEYS: job. ARGV: P, id, token, worker, now, lease_expires_at, max_attempts, stream, entry_id,
-- expires_at, record_ttl_s.
local key, id = KEYS[1], ARGV[2]
local f = redis.call('HMGET', key, 'status', 'attempts', 'error_message')
if f[1] ~= 'queued' and f[1] ~= 'running' then
  redis.call('XACK', ARGV[8], 'workers', ARGV[9])
  redis.call('XDEL', ARGV[8], ARGV[9])
  return {'skip'}
end
local attempts = tonumber(f[2])
if attempts >= tonumber(ARGV[7]) then
  local last = ''
  if f[3] then last = ' (last error: ' .. f[3] .. ')' end
  finish(key, id, 'failed', ARGV[5], ARGV[10], ARGV[11], 'attempts_exhausted',
    'gave up after ' .. attempts ..
    ' attempts: its worker stopped or failed before finishing each time' .. last)
  return {'exhausted'}
end
if f[1] == 'running' then redis.call('HINCRBY', key, 'reclaims', 1) end
transition(key, id, 'running')
redis.call('HINCRBY', key, 'attempts', 1)
redis.call('HSET', key, 'lease_token', ARGV[3], 'worker_id', ARGV[4], 'lease_expires_at', ARGV[6],
  'progress_step', 0)
redis.call('HSETNX', key, 'started_at', ARGV[5])
local s = redis.call('HMGET', key, 'preset', 'height', 'width', 'steps', 'seed', 'fps', 'attempts',
  'request_id')
return {'claimed', s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8]}
