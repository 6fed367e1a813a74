-- KEYS: the six job keys. ARGV: id, owner, token, worker, now, lease_expires_at, max_attempts, entry_id,
-- expires_at, record_ttl_s. Returns {'claimed', preset, height, width, steps, seed, fps, attempts,
-- request_id}, {'skip'} (the job is gone or terminal: its entry is dropped), {'exhausted'}, or
-- {'owner', owner} when the record's owner is not ARGV's (the caller retries with that owner's keys).
local id = ARGV[1]
local f = redis.call('HMGET', JOB, 'status', 'attempts', 'error_message', 'owner')
if f[1] ~= 'queued' and f[1] ~= 'running' then
  redis.call('XACK', STREAM, 'workers', ARGV[8])
  redis.call('XDEL', STREAM, ARGV[8])
  return {'skip'}
end
local owner = f[4] or ANONYMOUS
if owner ~= ARGV[2] then return {'owner', owner} end
local attempts = tonumber(f[2])
if attempts >= tonumber(ARGV[7]) then
  local last = ''
  if f[3] then last = ' (last error: ' .. f[3] .. ')' end
  finish(id, 'failed', ARGV[5], ARGV[9], ARGV[10], 'attempts_exhausted',
    'gave up after ' .. attempts ..
    ' attempts: its worker stopped or failed before finishing each time' .. last)
  return {'exhausted'}
end
if f[1] == 'running' then redis.call('HINCRBY', JOB, 'reclaims', 1) end
transition(id, 'running')
redis.call('HINCRBY', JOB, 'attempts', 1)
redis.call('HSET', JOB, 'lease_token', ARGV[3], 'worker_id', ARGV[4], 'lease_expires_at', ARGV[6],
  'progress_step', 0)
redis.call('HSETNX', JOB, 'started_at', ARGV[5])
local s = redis.call('HMGET', JOB, 'preset', 'height', 'width', 'steps', 'seed', 'fps', 'attempts',
  'request_id')
return {'claimed', s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8]}
